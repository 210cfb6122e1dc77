"""Benchmarks behind ``cmrl bench ...``: each returns a JSON-ready dict; the CLI only parses and prints.

- :mod:`.timing`: synchronised wall-clock timing and latency percentiles;
- :mod:`.sim`: environment steps and renders per second, against the brute-force reference renderer;
- :mod:`.encoder`: the frozen encoder's env-steps per second;
- :mod:`.ca`: collision-aware preprocessing images per second, by stage;
- :mod:`.train`: end-to-end PPO env-steps per second;
- :mod:`.deploy`: per-frame inference, loopback latency over zenoh (idle and under load), HIL against simulation;
- :mod:`.dashboard`: the dashboard's achieved update rate.

Speed targets live here, not in the test suite: timings depend on what else the machine runs.
"""
