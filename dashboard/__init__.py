"""The viser web dashboard (installed as ``cmrl_ti.dashboard``); see the dashboard issue."""
