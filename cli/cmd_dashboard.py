"""``cmrl dashboard``: live rollouts (or a deployed vehicle's telemetry) in the browser, with viser."""

from __future__ import annotations

import argparse

from .common import CommandError, build_config, config_options, port_number


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dashboard", parents=[config_options()], help="live rollouts in the browser (viser)",
                       description="Serve a web page that shows policies flying live: the garage, drones, "
                                   "trails, the camera frustum and depth, the selected drone's CA / VAE / LSTM "
                                   "images, actions, speed and flight counters, with controls for the scene, "
                                   "policy, number of drones and simulation speed.")
    p.add_argument("--policy", action="append", default=None,
                   help="policy to fly first (repeatable; the control lists these, policies/*, the baseline)")
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default 127.0.0.1, this machine only)")
    p.add_argument("--port", type=port_number, default=8080, help="port (default 8080); a busy port is an error")
    p.add_argument("--preset", default="mixed", help="scene preset (default mixed)")
    p.add_argument("--radius", type=float, default=None, help="density radius, m (default: the preset's)")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--drones", type=int, default=16, help="drones (1-64, default 16)")
    p.add_argument("--rate", type=float, default=20.0, help="display updates per second (default 20)")
    p.add_argument("--attach", default=None, metavar="VEHICLE",
                   help="show a deployed vehicle's telemetry over zenoh instead of a local simulation")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="zenoh endpoint (attach)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh configuration file (attach)")
    p.add_argument("--duration", type=float, default=None, help=argparse.SUPPRESS)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from cmrl_ti import runtime

    cfg = build_config(args)
    from cmrl_ti.dashboard.app import check_port

    check_port(args.host, args.port)  # an unknown host or a busy port, before anything loads
    if args.attach:
        from cmrl_ti.deploy.transport import key, loopback_config

        key(args.attach, "odom")
        loopback_config(connect=args.connect, config_file=args.zenoh_config)
        from cmrl_ti.dashboard.attach import AttachView

        view = AttachView(cfg, args.attach, host=args.host, port=args.port, connect=args.connect,
                          config_file=args.zenoh_config, rate_hz=args.rate)
        print(f"dashboard: http://{args.host}:{view.port} (attached to cmrl/{args.attach}/...)", flush=True)
        view.run(args.duration)
        return 0
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.dashboard.app import Dashboard, make_settings, policy_choices

    policies = list(args.policy or [])
    for spec in policies:
        load_policy(spec, cfg)  # a bad folder fails here, before the server starts
    from pathlib import Path

    first = policies[0] if policies else ("policies/cmrl" if Path("policies/cmrl/manifest.json").is_file()
                                          else "baseline/reactive")
    try:
        settings = make_settings(args.preset, args.seed, first, args.drones, args.radius)
    except ValueError as exc:
        raise CommandError(str(exc)) from None
    runtime.init(args.device, cpu_threads=args.threads)
    choices = list(dict.fromkeys([*policies, *policy_choices()]))
    try:
        dash = Dashboard(cfg, settings, host=args.host, port=args.port, policies=choices, rate_hz=args.rate)
    except OSError as exc:
        raise CommandError(str(exc)) from None
    print(f"dashboard: http://{args.host}:{dash.port} ({settings.drones} drones, {settings.policy}, "
          f"{settings.preset}; Ctrl-C stops)", flush=True)
    dash.run(args.duration)
    return 0
