"""``cmrl deploy policy|shaper|hil|run``: the deployment nodes over zenoh (loopback by default)."""

from __future__ import annotations

import argparse
import json
import sys

from cmrl_ti.deploy.launch import NODE_WAIT_S

from .common import CommandError, build_config, config_options, new_dataset_dir, output_dir, point3


def _net_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("network (default: loopback only, multicast scouting off)")
    g.add_argument("--vehicle", default="uav0", help="vehicle name in the key expressions cmrl/<vehicle>/...")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to, e.g. tcp/192.168.1.10:7447 (repeatable)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="zenoh JSON5 configuration (TLS, access control); replaces the defaults above")
    s = p.add_argument_group("scheduling (default: normal priority)")
    s.add_argument("--nice", type=int, default=None, metavar="N",
                   help="nice value for this node (-20..19; below 0 needs root or CAP_SYS_NICE)")
    s.add_argument("--realtime", type=int, default=None, metavar="PRIO",
                   help="SCHED_FIFO priority 1-99 for this node (Linux; needs root, CAP_SYS_NICE or rtprio)")
    return p


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="deployment nodes: policy, shaper, HIL vehicle, all three")
    dsub = p.add_subparsers(dest="deploy_command", required=True, metavar="NODE")
    parents = [config_options(), _net_options()]
    pol = dsub.add_parser("policy", parents=parents, help="companion-computer node: depth + odometry -> commands")
    pol.add_argument("--policy", required=True, help="policy folder, e.g. policies/cmrl")
    pol.add_argument("--runtime", choices=("torch", "onnx"), default="onnx",
                     help="inference engine: onnxruntime on policy.onnx (default) or the torch modules evaluation uses")
    pol.set_defaults(func=run_policy)
    sh = dsub.add_parser("shaper", parents=parents, help="10 Hz commands -> 100 Hz ruckig setpoints, watchdog")
    sh.set_defaults(func=run_shaper)
    hil = dsub.add_parser("hil", parents=parents, help="the simulator as the vehicle")
    hil.add_argument("--scene", required=True, action="append", help="scene file (repeatable: flights in each)")
    hil.add_argument("--flights", type=int, default=1, help="flights per scene (the scene's own start/goal first)")
    hil.add_argument("--seed", type=int, default=0, help="seed of the extra flights' endpoints")
    hil.add_argument("--out", default=None, help="folder for flights.json")
    hil.add_argument("--mavlink", default=None, metavar="ENDPOINT",
                     help="play a MAVLink autopilot at this endpoint (e.g. udpin:127.0.0.1:14540): offboard "
                          "setpoints in, LOCAL_POSITION_NED / ATTITUDE out, instead of zenoh setpoints and odometry")
    hil.add_argument("--wait", type=float, default=NODE_WAIT_S, metavar="S",
                     help=f"seconds to wait for the policy and shaper nodes to come up (default {NODE_WAIT_S:.0f})")
    hil.set_defaults(func=run_hil)
    mav = dsub.add_parser("mavlink", parents=parents, help="shaper setpoints -> MAVLink autopilot, its odometry back",
                          description="Stream the shaper's setpoints to a PX4 / ArduPilot flight controller as "
                                      "SET_POSITION_TARGET_LOCAL_NED and publish its LOCAL_POSITION_NED + ATTITUDE "
                                      "as odometry. Never arms or changes mode unless asked; stops streaming when "
                                      "the shaper fails safe or goes silent, so the autopilot's failsafe engages.")
    mav.add_argument("--mavlink", default="udpout:127.0.0.1:14540", metavar="ENDPOINT",
                     help="autopilot link: udpout:HOST:PORT, udpin:HOST:PORT, tcp:HOST:PORT or a serial device "
                          "such as /dev/ttyACM0,921600 (default udpout:127.0.0.1:14540, loopback)")
    mav.add_argument("--arm", action="store_true", help="send an arming command once setpoints stream")
    mav.add_argument("--offboard", action="store_true", help="request PX4 OFFBOARD mode once setpoints stream")
    mav.add_argument("--wait", type=float, default=10.0, metavar="S",
                     help="seconds to wait for the autopilot's heartbeat and position estimate (default 10)")
    mav.set_defaults(func=run_mavlink)
    rec = dsub.add_parser("record", parents=parents, help="record received depth + odometry as a dataset")
    rec.add_argument("--out", required=True, help="dataset folder to create")
    rec.add_argument("--duration", type=float, default=None, help="seconds to record (default: until Ctrl-C)")
    rec.set_defaults(func=run_record)
    rp = dsub.add_parser("replay", parents=[config_options()], help="the policy open loop on a ROS 2 bag's frames",
                         description="Feed a bag's depth frames and matched odometry to the policy node's core, "
                                     "open loop: the commands it would have sent, its inference time, and the "
                                     "frames skipped or rejected.")
    rp.add_argument("--bag", required=True, help="ROS 2 bag folder (sqlite3 or mcap)")
    rp.add_argument("--depth-topic", required=True, help="sensor_msgs/msg/Image topic")
    rp.add_argument("--odom-topic", required=True, help="nav_msgs/msg/Odometry topic")
    rp.add_argument("--policy", required=True, help="policy folder")
    rp.add_argument("--goal", type=point3, default=None, metavar="X,Y,Z", help="goal (default: each episode's end)")
    rp.add_argument("--runtime", choices=("torch", "onnx"), default="onnx", help="inference engine (default onnx)")
    rp.add_argument("--out", default=None, help="folder for commands.csv and replay.json")
    rp.set_defaults(func=run_replay)
    run = dsub.add_parser("run", parents=[config_options()], help="all three nodes on loopback; flight outcomes")
    run.add_argument("--policy", required=True, help="policy folder")
    run.add_argument("--scene", required=True, action="append", help="scene file (repeatable)")
    run.add_argument("--flights", type=int, default=1, help="flights per scene")
    run.add_argument("--runtime", choices=("torch", "onnx"), default="onnx", help="policy node's engine (default onnx)")
    run.add_argument("--vehicle", default="uav0", help="vehicle name")
    run.add_argument("--out", default="out/deploy", help="logs and flights.json (default out/deploy)")
    run.add_argument("--link", choices=("zenoh", "mavlink"), default="zenoh",
                     help="vehicle link: zenoh (default) or mavlink (the vehicle plays a MAVLink autopilot and a "
                          "mavlink node bridges it)")
    run.set_defaults(func=run_all)


def _net(args: argparse.Namespace) -> dict:
    return {"listen": args.listen, "connect": args.connect, "config_file": args.zenoh_config}


def check_network(args: argparse.Namespace) -> None:
    """Validate ``--listen``, ``--connect`` and ``--zenoh-config`` before anything starts."""
    from cmrl_ti.deploy.transport import key, loopback_config

    key(args.vehicle, "cmd")
    loopback_config(**_net(args))


def _priority(args: argparse.Namespace) -> None:
    from cmrl_ti.deploy.sched import apply_priority

    if args.nice is not None or args.realtime is not None:
        _log(f"{args.deploy_command}: {apply_priority(args.nice, args.realtime)}")


def _log(line: str) -> None:
    print(line, flush=True)


def run_policy(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.deploy.nodes import run_policy as node

    cfg = build_config(args)
    read_manifest(args.policy)  # fail fast on a bad folder
    check_network(args)
    _priority(args)
    runtime.init("cpu", cpu_threads=args.threads or 1)
    node(args.policy, cfg, vehicle=args.vehicle, runtime=args.runtime, log=_log, **_net(args))
    return 0


def run_shaper(args: argparse.Namespace) -> int:
    from cmrl_ti.deploy.nodes import run_shaper as node

    cfg = build_config(args)
    check_network(args)
    _priority(args)
    node(cfg, vehicle=args.vehicle, log=_log, **_net(args))
    return 0


def _flights(scenes, cfg, count: int, seed: int):
    from cmrl_ti.sim.plans import plan_for_scene

    out = []
    for k, scene in enumerate(scenes):
        plan = plan_for_scene(scene, cfg, flights=count, seed=seed)
        out += [(plan.start_m[i].tolist(), plan.goal_m[i].tolist(), k) for i in range(plan.size)]
    return out


def run_hil(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.deploy.nodes import run_hil as node
    from cmrl_ti.sim.scene import Scene

    if args.flights < 1:
        raise CommandError("--flights must be >= 1")
    if args.wait <= 0:
        raise CommandError("--wait must be positive")
    cfg = build_config(args)
    scenes = [Scene.load(s) for s in args.scene]
    check_network(args)
    if args.mavlink is not None:
        from cmrl_ti.deploy.mavlink import check_endpoint

        check_endpoint(args.mavlink)
    if args.out is not None:
        output_dir(args.out)
    _priority(args)
    runtime.init("cpu", cpu_threads=args.threads or 1)
    autopilot = None
    if args.mavlink is not None:
        from cmrl_ti.deploy.mavlink import MavlinkAutopilot

        autopilot = MavlinkAutopilot(args.mavlink, max_age_s=cfg.deploy.command_timeout_s)
    try:
        reports = node(cfg, scenes, _flights(scenes, cfg, args.flights, args.seed), vehicle=args.vehicle,
                       out_dir=args.out, log=_log, autopilot=autopilot, wait_timeout_s=args.wait,
                       wait_for=("policy", "shaper", "mavlink") if autopilot else ("policy", "shaper"), **_net(args))
    except TimeoutError as exc:
        raise CommandError(f"hil: {exc}; start them with --connect to this node's --listen endpoint (or use "
                           f"`cmrl deploy run`, which starts all of them), or wait longer with --wait") from None
    finally:
        if autopilot is not None:
            autopilot.close()
    ok = sum(r["outcome"] == "arrive" for r in reports)
    _log(f"hil: {ok}/{len(reports)} flights reached the goal")
    return 0


def run_mavlink(args: argparse.Namespace) -> int:
    from cmrl_ti.deploy.mavlink import check_endpoint
    from cmrl_ti.deploy.mavlink import run_mavlink as node

    cfg = build_config(args)
    check_network(args)
    check_endpoint(args.mavlink)
    if not args.wait > 0:
        raise CommandError(f"--wait must be positive, got {args.wait}")
    _priority(args)
    node(cfg, args.mavlink, vehicle=args.vehicle, arm=args.arm, offboard=args.offboard, wait_s=args.wait, log=_log,
         **_net(args))
    return 0


def run_replay(args: argparse.Namespace) -> int:
    import csv
    from pathlib import Path

    from cmrl_ti import runtime
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.deploy.bag import replay_bag

    cfg = build_config(args)
    read_manifest(args.policy)
    if not Path(args.bag).exists():
        raise CommandError(f"--bag {args.bag}: no such bag")
    if args.out is not None:
        output_dir(args.out)
    runtime.init("cpu", cpu_threads=args.threads or 1)
    summary, rows = replay_bag(args.bag, args.policy, cfg, depth_topic=args.depth_topic, odom_topic=args.odom_topic,
                               goal_m=args.goal, runtime=args.runtime)
    if args.out is not None:
        out = Path(args.out)
        (out / "replay.json").write_text(json.dumps(summary, indent=2) + "\n")
        keys = ["episode", "stamp_ns", "reason", "acc_x", "acc_y", "acc_z", "yaw_rate"]
        with open(out / "commands.csv", "w", newline="") as f:
            w = csv.DictWriter(f, keys)
            w.writeheader()
            w.writerows(rows)
    print(json.dumps(summary, indent=2))
    return 0


def run_record(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime
    from cmrl_ti.deploy.nodes import run_record as node

    cfg = build_config(args)
    check_network(args)
    if args.duration is not None and not args.duration > 0:
        raise CommandError(f"--duration must be positive, got {args.duration}")
    new_dataset_dir(args.out)
    runtime.init("cpu", cpu_threads=args.threads or 1)
    manifest = node(cfg, args.out, vehicle=args.vehicle, duration_s=args.duration, log=_log, **_net(args))
    _log(f"record: {manifest['episodes']} episodes, {manifest['frames']} frames -> {args.out}")
    return 0


def run_all(args: argparse.Namespace) -> int:
    from cmrl_ti.agent.manifest import read_manifest
    from cmrl_ti.deploy.launch import launch
    from cmrl_ti.sim.scene import Scene

    if args.flights < 1:
        raise CommandError("--flights must be >= 1")
    read_manifest(args.policy)
    for s in args.scene:
        Scene.load(s)
    build_config(args)  # validate overrides before starting anything
    output_dir(args.out)
    passthrough = [a for o in args.overrides for a in ("--set", o)]
    if args.config:
        passthrough += ["--config", args.config]
    if args.profile:
        passthrough += ["--profile", args.profile]
    reports = launch(args.policy, args.scene, args.out, flights=args.flights, vehicle=args.vehicle,
                     config_args=passthrough, runtime=args.runtime, link=args.link)
    for r in reports:
        print(f"flight {r['flight']}: {r['outcome']} after {r['time_s']:.1f} s, {r['path_m']:.1f} m, depth->command "
              f"p99 {r['depth_to_command_ms_p99']:.1f} ms")
    ok = sum(r["outcome"] == "arrive" for r in reports)
    print(json.dumps({"flights": len(reports), "arrived": ok, "out": args.out}))
    sys.stdout.flush()
    return 0
