"""The viser web dashboard (installed as ``cmrl_ti.dashboard``): live rollouts (``app``, ``live``) or a
deployed vehicle's telemetry over zenoh (``attach``).
"""
