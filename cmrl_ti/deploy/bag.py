"""ROS 2 bags as a data source: depth + odometry recorded on a real drone, read with ``rosbags`` (pure Python;
no ROS installation). Both storage formats (sqlite3 and mcap) are read.

- Depth: ``sensor_msgs/msg/Image`` in ``16UC1`` / ``mono16`` (millimetres, RealSense style) or ``32FC1``
  (metres); NaN, inf and non-positive readings are invalid (0 mm). Frames then go through the deployment
  depth adapter (:func:`cmrl_ti.deploy.depth.adapt_depth_mm`), exactly as the policy node sees them.
- Odometry: ``nav_msgs/msg/Odometry`` in ROS's REP 103 frames, which are the project's: an ENU world and a
  FLU body (``twist`` in the body frame, rotated into the world here).
- Each depth frame is matched to the odometry sample nearest in time (header stamps), within
  ``max_odom_gap_s``. Problems are counted skips, never crashes: frames with another encoding, a duplicated
  stamp, no odometry close enough, or an image whose size does not match its data; stamps out of order are
  sorted (and counted). A missing topic, a topic of the wrong type, or a bag with no usable frame is an error
  naming the topic.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.frames import depth_to_mm
from . import messages, ned

DEPTH_TYPE = "sensor_msgs/msg/Image"
ODOM_TYPE = "nav_msgs/msg/Odometry"
ENCODINGS = ("16UC1", "mono16", "32FC1")


@dataclass
class BagFrames:
    """Depth frames of a bag matched to odometry, in stamp order."""

    stamps_ns: np.ndarray
    """Header stamp of each frame. Shape: (N,), int64."""
    depth_mm: list[np.ndarray]
    """Each frame as uint16 millimetres (0 = invalid), at the camera's own resolution."""
    odometry: list[messages.Odometry]
    """The matched odometry (project frames)."""
    skipped: Counter = field(default_factory=Counter)
    """Frames not used, by reason, and other counts (``reordered``)."""


def _stamp_ns(header: Any, fallback_ns: int) -> int:
    ns = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return ns if ns > 0 else int(fallback_ns)


def image_to_mm(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` depth message as uint16 millimetres (H, W); ``ValueError`` for another encoding
    or data that does not fit its size.
    """
    enc = msg.encoding
    if enc not in ENCODINGS:
        raise ValueError(f"encoding {enc!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = 2 if enc != "32FC1" else 4
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if h < 1 or w < 1 or step < w * itemsize or data.size < h * step:
        raise ValueError("size")
    rows = data[: h * step].reshape(h, step)[:, : w * itemsize]
    order = ">" if msg.is_bigendian else "<"
    if enc == "32FC1":
        return depth_to_mm(np.ascontiguousarray(rows).view(f"{order}f4").reshape(h, w))
    return np.ascontiguousarray(rows).view(f"{order}u2").reshape(h, w).astype(np.uint16)


def odometry_to_message(msg: Any, stamp_ns: int) -> messages.Odometry:
    """``nav_msgs/Odometry`` (REP 103: ENU world, FLU body, twist in the body frame) as project odometry."""
    q = msg.pose.pose.orientation
    w, x, y, z = float(q.w), float(q.x), float(q.y), float(q.z)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(n) or n < 1e-6:
        raise ValueError("orientation")
    w, x, y, z = w / n, x / n, y / n, z / n
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    p, v, om = msg.pose.pose.position, msg.twist.twist.linear, msg.twist.twist.angular
    vel_w = r @ np.array([v.x, v.y, v.z], np.float64)
    values = [p.x, p.y, p.z, *vel_w, om.x, om.y, om.z]
    if not all(np.isfinite(values)):
        raise ValueError("not finite")
    return messages.Odometry(messages.header(0, stamp_ns), (float(p.x), float(p.y), float(p.z)),
                             tuple(float(c) for c in vel_w), tuple(float(c) for c in ned.matrix_to_euler(r)),
                             (float(om.x), float(om.y), float(om.z)))


def read_bag(path: str | Path, depth_topic: str, odom_topic: str, *, max_odom_gap_s: float = 0.1) -> BagFrames:
    """Depth frames of ``depth_topic`` matched to ``odom_topic`` (see the module docstring)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(2, "no such bag", str(path))
    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as exc:  # rosbags raises its own types for a folder that is no bag
        raise ValueError(f"{path}: not a readable ROS 2 bag ({exc})") from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        for topic, want, flag in ((depth_topic, DEPTH_TYPE, "--depth-topic"), (odom_topic, ODOM_TYPE, "--odom-topic")):
            if topic not in topics:
                raise ValueError(f"{flag} {topic}: not in {path} (topics: {', '.join(sorted(topics)) or 'none'})")
            if topics[topic] != want:
                raise ValueError(f"{flag} {topic}: is {topics[topic]}, expected {want}")
        skipped: Counter = Counter()
        odo: list[tuple[int, messages.Odometry]] = []
        frames: list[tuple[int, np.ndarray]] = []
        encodings: Counter = Counter()
        conns = [c for c in reader.connections if c.topic in (depth_topic, odom_topic)]
        for conn, t_ns, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = _stamp_ns(msg.header, t_ns)
            if conn.topic == odom_topic:
                try:
                    odo.append((stamp, odometry_to_message(msg, stamp)))
                except ValueError:
                    skipped["odometry_invalid"] += 1
                continue
            encodings[msg.encoding] += 1
            try:
                frames.append((stamp, image_to_mm(msg)))
            except ValueError as exc:
                skipped["wrong_encoding" if str(exc).startswith("encoding") else "bad_image_size"] += 1
    finally:
        reader.close()
    if not frames:
        seen = ", ".join(f"{e} x{n}" for e, n in encodings.items()) or "no messages"
        raise ValueError(f"--depth-topic {depth_topic}: no usable depth frame in {path} ({seen}; expected "
                         f"{' or '.join(ENCODINGS)})")
    if not odo:
        raise ValueError(f"--odom-topic {odom_topic}: no usable odometry in {path}")
    return _match(frames, odo, skipped, max_odom_gap_s)


def _match(frames, odo, skipped: Counter, max_gap_s: float) -> BagFrames:
    for name, seq in (("reordered", frames), ("odometry_reordered", odo)):
        stamps = [s for s, _ in seq]
        skipped[name] += int(np.sum(np.diff(stamps) < 0)) if len(stamps) > 1 else 0
        seq.sort(key=lambda item: item[0])
    odo_t = np.array([s for s, _ in odo], np.int64)
    out_t, out_d, out_o = [], [], []
    last = None
    for stamp, mm in frames:
        if stamp == last:
            skipped["duplicate_stamp"] += 1
            continue
        last = stamp
        j = int(np.searchsorted(odo_t, stamp))
        cands = [k for k in (j - 1, j) if 0 <= k < len(odo_t)]
        k = min(cands, key=lambda c: abs(int(odo_t[c]) - stamp))
        if abs(int(odo_t[k]) - stamp) * 1e-9 > max_gap_s:
            skipped["no_odometry_within_gap"] += 1
            continue
        out_t.append(stamp), out_d.append(mm), out_o.append(odo[k][1])
    return BagFrames(np.array(out_t, np.int64), out_d, out_o, skipped)


def episodes(bag: BagFrames, max_gap_s: float = 1.0) -> list[np.ndarray]:
    """Index arrays of the frames of each episode: a gap of more than ``max_gap_s`` between frames ends one."""
    if len(bag.stamps_ns) == 0:
        return []
    cut = np.flatnonzero(np.diff(bag.stamps_ns) * 1e-9 > max_gap_s) + 1
    return [idx for idx in np.split(np.arange(len(bag.stamps_ns)), cut) if len(idx)]


def import_bag(path: str | Path, out_dir: str | Path, cfg, *, depth_topic: str, odom_topic: str,
               goal_m: tuple[float, float, float] | None = None, max_odom_gap_s: float = 0.1,
               max_frame_gap_s: float = 1.0) -> dict[str, Any]:
    """Write a bag's matched frames as a representation dataset (the format ``cmrl train finetune`` reads).

    Each frame: depth through the deployment adapter, its CA image, ``s_t`` from the matched odometry and the
    goal (``goal_m``, or where the episode ends), and a zero action (a bag has no policy commands). Returns the
    dataset manifest with the skip counts under ``"bag"``.
    """
    import torch

    from ..agent.manifest import camera_signature
    from ..represent.collision_aware import CollisionAwareProcessor
    from ..represent.dataset import DatasetWriter
    from .controller import odom_state
    from .depth import adapt_depth_mm

    bag = read_bag(path, depth_topic, odom_topic, max_odom_gap_s=max_odom_gap_s)
    ca = CollisionAwareProcessor(cfg.camera, cfg.represent.ca, "cpu")
    eps = episodes(bag, max_frame_gap_s)
    writer = DatasetWriter(out_dir, manifest_extra={
        "camera": camera_signature(cfg.camera), "policy": "recorded",
        "collect": {"source": f"ros2 bag {Path(path).name}", "depth_topic": depth_topic, "odom_topic": odom_topic},
        "bag": {"frames": len(bag.stamps_ns), "skipped": dict(bag.skipped)}})
    for k, idx in enumerate(eps):
        end = bag.odometry[idx[-1]].pos_m
        goal = messages.Goal(messages.header(0, 0), k, tuple(goal_m) if goal_m is not None else end)
        raw = np.stack([adapt_depth_mm(bag.depth_mm[i], cfg.camera) for i in idx])
        state = np.stack([odom_state(bag.odometry[i], goal, cfg.reward)[0].numpy() for i in idx])
        writer.add_episode(raw, ca(torch.from_numpy(raw)).numpy(), state, np.zeros((len(idx), 4), np.float32),
                           scene_seed=0)
    return writer.close()


def replay_bag(path: str | Path, policy_spec: str, cfg, *, depth_topic: str, odom_topic: str,
               goal_m: tuple[float, float, float] | None = None, runtime: str = "onnx",
               max_odom_gap_s: float = 0.1, max_frame_gap_s: float = 1.0) -> tuple[dict[str, Any], list[dict]]:
    """Run the policy node's core open loop on a bag's frames: what it would have commanded.

    Frames are fed in stamp order with their matched odometry (episodes as in :func:`import_bag`, each with
    its goal). Returns a summary (commands, inference time, frames skipped, rejected by the depth adapter or
    not commanded, by reason) and one row per frame.
    """
    from .controller import PolicyCore, load_controller

    bag = read_bag(path, depth_topic, odom_topic, max_odom_gap_s=max_odom_gap_s)
    core = PolicyCore(load_controller(policy_spec, cfg, runtime), cfg)
    rows: list[dict[str, Any]] = []
    reasons: Counter = Counter()
    for k, idx in enumerate(episodes(bag, max_frame_gap_s)):
        end = bag.odometry[idx[-1]].pos_m
        core.on_goal(messages.Goal(messages.header(k, 0), k, tuple(goal_m) if goal_m is not None else end))
        for i in idx:
            t = int(bag.stamps_ns[i])
            core.on_odom(bag.odometry[i], t)
            mm = bag.depth_mm[i]
            frame = messages.DepthFrame(messages.header(int(i), t), int(mm.shape[1]), int(mm.shape[0]),
                                        mm.astype("<u2").tobytes())
            try:
                out = core.on_depth(frame, t)
            except ValueError:  # the adapter refused the image
                reasons["rejected_by_depth_adapter"] += 1
                continue
            reasons[core.reason] += 1
            row = {"episode": k, "stamp_ns": t, "reason": core.reason}
            if out is not None:
                row.update(acc_x=out[0], acc_y=out[1], acc_z=out[2], yaw_rate=out[3])
            rows.append(row)
    inf = np.asarray(core.inference_ms) if core.inference_ms else np.zeros(1)
    summary = {"bag": str(path), "policy": policy_spec, "runtime": runtime, "frames_matched": len(bag.stamps_ns),
               "commands": int(reasons.get("commanding", 0)), "outcomes": dict(reasons),
               "skipped": dict(bag.skipped), "inference_ms_p50": float(np.percentile(inf, 50)),
               "inference_ms_p99": float(np.percentile(inf, 99))}
    return summary, rows
