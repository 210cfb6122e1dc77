"""ROS 2 bags in: a bag written here with rosbags (synthetic depth in both encodings, and odometry) imports to a
dataset that loads and fine-tunes; bad bags are refused with one line or counted."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cmrl_ti.cli.main import main

SHIPPED = Path(__file__).resolve().parents[1] / "policies" / "cmrl"


def write_bag(path: Path, *, encoding: str = "16UC1", frames: int = 30, odom: bool = True, storage: str = "sqlite3",
              shuffle: bool = False, duplicate: bool = False, odom_gap: tuple[int, int] | None = None,
              pause_s: float = 0.0) -> Path:
    """A bag with ``/camera/depth`` (80 x 60 depth: a wall at 6 m, a pole at 2 m) at 10 Hz and ``/odom`` at
    50 Hz (flying north at 1 m/s, facing north); ``pause_s`` > 1 s halfway makes two episodes."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    Image, Odometry = ts.types["sensor_msgs/msg/Image"], ts.types["nav_msgs/msg/Odometry"]
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    geo = {n: ts.types[f"geometry_msgs/msg/{n}"] for n in ("Pose", "PoseWithCovariance", "Twist",
                                                           "TwistWithCovariance", "Point", "Quaternion", "Vector3")}
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    t0 = 1_700_000_000 * 10**9

    def header(ns: int, frame: str):
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame)

    depth_m = np.full((60, 80), 6.0)
    depth_m[:, 38:42] = 2.0
    depth_m[:5] = np.nan  # invalid rows
    if encoding == "32FC1":
        data, step = depth_m.astype("<f4").tobytes(), 80 * 4
    else:
        data, step = np.nan_to_num(np.round(depth_m * 1000), nan=0).astype("<u2").tobytes(), 80 * 2
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cd = w.add_connection("/camera/depth", Image.__msgtype__, typestore=ts)
        co = w.add_connection("/odom", Odometry.__msgtype__, typestore=ts) if odom else None
        pause = lambda k, half: int(pause_s * 1e9) if k >= half else 0
        stamps = [t0 + k * 100_000_000 + pause(k, frames // 2) for k in range(frames)]
        if duplicate:
            stamps[5] = stamps[4]
        order = np.random.default_rng(0).permutation(frames) if shuffle else range(frames)
        for pos, k in enumerate(order):  # arrival (bag) time in order; header stamps possibly not
            img = Image(header=header(stamps[k], "camera"), height=60, width=80, encoding=encoding, is_bigendian=0,
                        step=step, data=np.frombuffer(data, np.uint8))
            w.write(cd, stamps[pos], ts.serialize_cdr(img, Image.__msgtype__))
        if co is not None:
            for k in range(frames * 5):
                ns = t0 + k * 20_000_000 + pause(k, frames * 5 // 2)
                if odom_gap and odom_gap[0] <= k < odom_gap[1]:
                    continue
                y = 1.0 + 0.02 * k
                q = geo["Quaternion"](x=0.0, y=0.0, z=np.sin(np.pi / 4), w=np.cos(np.pi / 4))  # yaw pi/2: north
                pose = geo["PoseWithCovariance"](pose=geo["Pose"](position=geo["Point"](x=0.0, y=y, z=3.0),
                                                                  orientation=q), covariance=np.zeros(36))
                # Body-frame twist (REP 103): 1 m/s forward is north in the world.
                twist = geo["TwistWithCovariance"](twist=geo["Twist"](linear=geo["Vector3"](x=1.0, y=0.0, z=0.0),
                                                                      angular=geo["Vector3"](x=0.0, y=0.0, z=0.0)),
                                                   covariance=np.zeros(36))
                msg = Odometry(header=header(ns, "odom"), child_frame_id="base_link", pose=pose, twist=twist)
                w.write(co, ns, ts.serialize_cdr(msg, Odometry.__msgtype__))
    return path


@pytest.mark.parametrize("encoding, storage", [("16UC1", "sqlite3"), ("32FC1", "mcap")])
def test_bag_imports_to_a_dataset_with_matched_odometry(tmp_path, encoding, storage):
    from cmrl_ti.config import Config
    from cmrl_ti.deploy.bag import read_bag
    from cmrl_ti.represent.dataset import load_dataset

    bag = write_bag(tmp_path / "bag", encoding=encoding, storage=storage)
    frames = read_bag(bag, "/camera/depth", "/odom")
    assert len(frames.depth_mm) == 30 and sum(frames.skipped.values()) == 0
    assert frames.depth_mm[0][30, 40] == 2000 and frames.depth_mm[0][30, 0] == 6000 and frames.depth_mm[0][0, 0] == 0
    o = frames.odometry[3]  # frame 3 at 0.3 s is matched to odometry sample 15: y = 1.3
    assert o.pos_m == pytest.approx((0.0, 1.3, 3.0)) and o.vel_mps == pytest.approx((0.0, 1.0, 0.0), abs=1e-9)
    assert o.euler_rad[2] == pytest.approx(np.pi / 2)
    assert main(["dataset", "import-bag", str(bag), "--depth-topic", "/camera/depth", "--odom-topic", "/odom",
                 "--goal", "0,20,3", "--out", str(tmp_path / "data")]) == 0
    ds = load_dataset(tmp_path / "data")
    cam = Config().camera
    assert ds.frames == 30 and ds.raw_m.shape[1:] == (cam.height_px, cam.width_px)
    assert ds.manifest["bag"]["skipped"] == {} or not any(ds.manifest["bag"]["skipped"].values())


def test_bag_problems_are_counted_skips(tmp_path):
    from cmrl_ti.deploy.bag import read_bag

    frames = read_bag(write_bag(tmp_path / "bag", shuffle=True, duplicate=True, odom_gap=(50, 75)),
                      "/camera/depth", "/odom")
    assert frames.skipped["reordered"] > 0 and np.all(np.diff(frames.stamps_ns) > 0)  # sorted
    assert frames.skipped["duplicate_stamp"] == 1
    assert frames.skipped["no_odometry_within_gap"] == 3  # frames at 1.1, 1.2, 1.3 s: odometry missing 1.0-1.5 s
    assert len(frames.depth_mm) == 30 - 1 - 3


@pytest.mark.parametrize("kind, message", [
    ("missing-topic", "--odom-topic /odom: not in"),
    ("wrong-encoding", "--depth-topic /camera/depth: no usable depth frame"),
    ("wrong-type", "--depth-topic /odom: is nav_msgs/msg/Odometry, expected sensor_msgs/msg/Image"),
])
def test_bad_bags_are_refused_with_one_line(tmp_path, capsys, kind, message):
    bag = write_bag(tmp_path / "bag", odom=kind != "missing-topic", encoding="rgb8" if kind == "wrong-encoding" else "16UC1")
    depth = "/odom" if kind == "wrong-type" else "/camera/depth"
    status = main(["dataset", "import-bag", str(bag), "--depth-topic", depth, "--odom-topic", "/odom",
                   "--out", str(tmp_path / "data")])
    err = capsys.readouterr().err
    assert status == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "data").exists()


@pytest.mark.skipif(not SHIPPED.is_dir(), reason="no shipped policy")
def test_imported_bag_fine_tunes_and_replays(tmp_path, capsys):
    bag = write_bag(tmp_path / "bag", frames=40, pause_s=3.0)  # two episodes: one is held out
    assert main(["dataset", "import-bag", str(bag), "--depth-topic", "/camera/depth", "--odom-topic", "/odom",
                 "--goal", "0,20,3", "--out", str(tmp_path / "data")]) == 0
    assert main(["train", "finetune", "--data", str(tmp_path / "data"), "--policy", str(SHIPPED), "--epochs", "1",
                 "--out", str(tmp_path / "ft")]) == 0
    assert (tmp_path / "ft" / "manifest.json").is_file()
    capsys.readouterr()
    assert main(["deploy", "replay", "--bag", str(bag), "--depth-topic", "/camera/depth", "--odom-topic", "/odom",
                 "--policy", str(SHIPPED), "--goal", "0,20,3", "--out", str(tmp_path / "replay")]) == 0
    summary = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert summary["frames_matched"] == 40 and summary["commands"] > 30
    assert summary["inference_ms_p99"] > 0
    assert (tmp_path / "replay" / "commands.csv").read_text().count("\n") == 41
