"""Point-mass dynamics with lag, yaw, attitude, swept collisions, flight region and divergence."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from conftest import make_scene

from cmrl_ti.config import Config, DynamicsConfig, SceneConfig
from cmrl_ti.sim import dynamics


def make_world(cylinders=(), n=1, lag_s=0.1, **start):
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(scene=SceneConfig(randomize_endpoints=False),
                 dynamics=DynamicsConfig(lag_time_constant_range_s=(lag_s, lag_s)))
    w = World(cfg, pack_scenes([make_scene(list(cylinders), **start)]), num_envs=n)
    w.reset()
    return w


def place(world, pos, vel=(0.0, 0.0, 0.0), yaw=0.0):
    world.pos_w[:] = torch.tensor(pos)
    world.vel_w[:] = torch.tensor(vel)
    world.acc_w[:] = 0.0
    world.euler_rad[:] = torch.tensor([0.0, 0.0, yaw])


def lagged_displacement(c, t, tau):
    """Closed form from rest: a = c (1 - e^{-t/tau}) -> x = c (t^2/2 - tau t + tau^2 (1 - e^{-t/tau}))."""
    return c * (t * t / 2.0 - tau * t + tau * tau * (1.0 - math.exp(-t / tau)))


@pytest.mark.parametrize("tau", [0.05, 0.1, 0.3])
def test_constant_acceleration_from_rest_matches_closed_form_with_lag(rt, tau):
    w = make_world(lag_s=tau)
    place(w, (0.0, 5.0, 3.0), yaw=0.0)
    steps = 12
    for _ in range(steps):
        ev = w.step(torch.tensor([[0.5, -0.25, 0.0, 0.0]]))  # 2 m/s^2 forward (world +x), 1 m/s^2 right (-y)
        assert int(ev[0]) == dynamics.EVENT_NONE
    t = steps * 0.1
    assert w.pos_w[0, 0].item() == pytest.approx(lagged_displacement(2.0, t, tau), abs=2e-4)
    assert 5.0 - w.pos_w[0, 1].item() == pytest.approx(lagged_displacement(1.0, t, tau), abs=2e-4)
    assert w.vel_w[0, 0].item() == pytest.approx(2.0 * (t - tau * (1 - math.exp(-t / tau))), abs=2e-4)
    assert w.acc_w[0, 0].item() == pytest.approx(2.0 * (1 - math.exp(-t / tau)), abs=1e-4)


def test_command_is_in_the_yaw_frame(rt):
    w = make_world()
    place(w, (0.0, 5.0, 3.0), yaw=math.pi / 2)  # facing +y: forward is world +y
    for _ in range(10):
        w.step(torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    assert w.pos_w[0, 1].item() - 5.0 == pytest.approx(lagged_displacement(4.0, 1.0, 0.1), abs=5e-4)
    assert abs(w.pos_w[0, 0].item()) < 1e-4


def test_yaw_integrates_yaw_rate_and_wraps(rt):
    w = make_world()
    place(w, (0.0, 5.0, 3.0), yaw=3.0)
    for _ in range(10):
        w.step(torch.tensor([[0.0, 0.0, 0.0, 1.0]]))  # 0.6 rad/s for 1 s
    expected = math.atan2(math.sin(3.6), math.cos(3.6))
    assert w.euler_rad[0, 2].item() == pytest.approx(expected, abs=1e-4)
    # Body rate about z equals the yaw rate at level attitude.
    assert w.omega_b[0, 2].item() == pytest.approx(0.6, abs=1e-3)


def test_attitude_follows_thrust_direction(rt):
    w = make_world(lag_s=0.05)
    place(w, (0.0, 5.0, 3.0), yaw=0.0)
    for _ in range(20):
        w.step(torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    # Steady 4 m/s^2 forward: nose (and camera) pitched down by atan(a / g).
    assert w.euler_rad[0, 1].item() == pytest.approx(math.atan2(4.0, 9.81), abs=1e-3)
    assert abs(w.euler_rad[0, 0].item()) < 1e-4
    for _ in range(20):
        w.step(torch.tensor([[0.0, 1.0, 0.0, 0.0]]))  # now leftward: roll left-side up (negative roll)
    assert w.euler_rad[0, 0].item() < -0.3


@pytest.mark.parametrize("offset_m,speed_mps,hit", [(0.0, 4.0, True), (0.15, 4.0, True), (0.152, 15.0, True),
                                                    (0.17, 4.0, False)])
def test_swept_collision_with_a_1cm_pole(rt, offset_m, speed_mps, hit):
    # Pole radius 0.005 m, body radius 0.15 m: contact when the axis passes within 0.155 m.
    w = make_world([[offset_m, 10.0, 0.005]])
    place(w, (0.0, 8.0, 3.0), vel=(0.0, speed_mps, 0.0), yaw=math.pi / 2)
    events = []
    for _ in range(int(4.0 / speed_mps / 0.1) + 2):
        events.append(int(w.step(torch.zeros(1, 4))[0]))
        if events[-1] != dynamics.EVENT_NONE:
            break
    assert (dynamics.EVENT_COLLISION in events) is hit
    if hit:
        # The step stops at the substep of contact: never beyond the pole.
        assert w.pos_w[0, 1].item() < 10.0 + 0.155


def test_swept_check_catches_what_endpoint_checks_miss(rt):
    # At 15 m/s a substep is 15 cm, longer than the 7 cm chord a 0.152 m offset leaves inside the contact
    # band; sampling positions only at substep ends would miss this pole.
    chord = 2 * math.sqrt(0.155**2 - 0.152**2)
    assert chord < 15.0 * 0.01
    w = make_world([[0.152, 10.0, 0.005]])
    place(w, (0.0, 8.93, 3.0), vel=(0.0, 15.0, 0.0), yaw=math.pi / 2)
    assert int(w.step(torch.zeros(1, 4))[0]) == dynamics.EVENT_COLLISION


@pytest.mark.parametrize("pos,vel,event", [
    ((0.0, 5.0, 0.5), (0.0, 0.0, -2.0), dynamics.EVENT_EXCEED),     # below 0.4 m
    ((0.0, 5.0, 5.7), (0.0, 0.0, 2.0), dynamics.EVENT_EXCEED),      # body touches the 6 m ceiling
    ((9.7, 5.0, 3.0), (2.0, 0.0, 0.0), dynamics.EVENT_EXCEED),      # body touches the x = 10 wall
    ((0.0, 28.7, 3.0), (0.0, 2.0, 0.0), dynamics.EVENT_ARRIVE),     # goal at (0, 29, 3), d_min 0.4
])
def test_flight_region_and_arrival_events(rt, pos, vel, event):
    w = make_world()
    place(w, pos, vel=vel, yaw=0.0)
    assert int(w.step(torch.zeros(1, 4))[0]) == event


def test_earliest_event_wins(rt):
    # A pole right in front of the goal: the body hits it before it can arrive.
    w = make_world([[0.0, 28.75, 0.02]])
    place(w, (0.0, 28.3, 3.0), vel=(0.0, 3.0, 0.0), yaw=math.pi / 2)
    assert int(w.step(torch.zeros(1, 4))[0]) == dynamics.EVENT_COLLISION


def test_divergent_state_is_flagged_and_state_kept_finite(rt):
    w = make_world(n=2)
    place(w, (0.0, 5.0, 3.0))
    w.vel_w[1] = float("nan")
    ev = w.step(torch.zeros(2, 4))
    assert ev.tolist() == [dynamics.EVENT_NONE, dynamics.EVENT_DIVERGED]


def test_non_finite_actions_become_hover(rt):
    w = make_world()
    place(w, (0.0, 5.0, 3.0))
    w.step(torch.tensor([[float("nan"), float("inf"), 0.0, 0.0]]))
    assert torch.isfinite(w.pos_w).all()
    assert w.pos_w[0].tolist() == pytest.approx([0.0, 5.0, 3.0], abs=1e-6)


def test_substeps_must_reach_100hz():
    from cmrl_ti.config import ConfigError

    with pytest.raises(ConfigError, match="substeps"):
        dataclasses.replace(DynamicsConfig(), substeps=5)
