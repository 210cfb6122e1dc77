"""deploy/shaping.py: jerk and acceleration limits, the watchdog and its failsafe, flat attitude."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cmrl_ti.config import Config
from cmrl_ti.deploy.shaping import Shaper, flat_attitude

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "policies" / "cmrl"


def _fly_shaper(commands_until_s: float, total_s: float, acc=(4.0, 0.0, 0.0), rate=0.0, seed=None):
    cfg = Config()
    s = Shaper(cfg)
    s.sync([0.0, 1.0, 3.0], math.pi / 2)
    rng = np.random.default_rng(seed) if seed is not None else None
    out = []
    t = 0.0
    for k in range(round(total_s * 100)):
        if k % 10 == 0 and t < commands_until_s:
            a = rng.uniform(-6, 6, 3) if rng is not None else acc
            s.command(a, rng.uniform(-1, 1) if rng is not None else rate, t)
        out.append((t, s.step(t)))
        t += 0.01
    return cfg, s, out


def test_watchdog_engages_within_three_periods_and_brakes_to_a_hold():
    _cfg, _, out = _fly_shaper(commands_until_s=1.0, total_s=4.0)
    last_cmd = 0.9
    modes = [(t, sp.mode) for t, sp in out]
    first_fs = next(t for t, mode in modes if mode == "failsafe")
    assert last_cmd + 0.3 - 1e-9 <= first_fs <= last_cmd + 0.3 + 0.011
    assert all(mode == "track" for t, mode in modes if t < first_fs)
    end = out[-1][1]
    assert np.abs(end.vel_mps).max() < 1e-6 and np.abs(end.acc_mps2).max() < 1e-6
    held = [sp.pos_m for t, sp in out if t > 3.5]
    assert np.ptp(np.array(held), axis=0).max() < 1e-6


def test_fresh_commands_release_the_failsafe():
    cfg = Config()
    s = Shaper(cfg)
    s.sync([0.0, 0.0, 3.0], 0.0)
    s.command([1.0, 0.0, 0.0], 0.0, 0.0)
    assert s.step(0.5).mode == "failsafe"
    s.command([1.0, 0.0, 0.0], 0.0, 0.6)
    assert s.step(0.61).mode == "track"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shaper_respects_jerk_and_acceleration_limits(seed):
    cfg, s, out = _fly_shaper(commands_until_s=3.0, total_s=5.0, seed=seed)
    acc = np.array([sp.acc_mps2 for _, sp in out])
    vel = np.array([sp.vel_mps for _, sp in out])
    lim = s.acc_limit
    assert (np.abs(acc) <= lim + 1e-6).all()
    jerk = np.abs(np.diff(acc, axis=0)) / 0.01
    assert jerk.max() <= cfg.deploy.max_jerk_mps3 * (1 + 1e-6)
    assert np.abs(vel).max() <= cfg.deploy.max_speed_mps + 1e-6
    assert s.clamped > 0  # the random commands went beyond the limits and were clamped


def test_flat_attitude_hover_and_tilt():
    q, thrust = flat_attitude(np.zeros(3), 0.0, 0.72, 9.81)
    assert np.allclose(q, [1, 0, 0, 0]) and thrust == pytest.approx(0.72 * 9.81)
    q, thrust = flat_attitude(np.array([9.81, 0.0, 0.0]), 0.0, 1.0, 9.81)
    assert thrust == pytest.approx(9.81 * math.sqrt(2))
    from scipy.spatial.transform import Rotation

    pitch = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX")[1]
    assert pitch == pytest.approx(math.pi / 4)  # nose down to accelerate forward (+x)
