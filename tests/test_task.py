"""Observation layout, reward terms against hand-computed values, and the rsl-rl VecEnv contract."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import make_scene

from cmrl_ti.config import Config, EpisodeConfig, RewardConfig, SceneConfig
from cmrl_ti.sim import dynamics


def make_world(n=1, cylinders=(), **cfg_kw):
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    cfg = Config(scene=SceneConfig(randomize_endpoints=False), **cfg_kw)
    w = World(cfg, pack_scenes([make_scene(list(cylinders))]), num_envs=n)
    w.reset()
    return w


def test_observation_layout(rt):
    from cmrl_ti.task import navigation

    w = make_world()
    # Goal (0, 29, 3). Put the drone at (3, 25, 2) with velocity (1, 2, 0.5).
    w.pos_w[0] = torch.tensor([3.0, 25.0, 2.0])
    w.vel_w[0] = torch.tensor([1.0, 2.0, 0.5])
    obs = navigation.observation(w, RewardConfig())[0]
    assert obs.shape == (navigation.OBS_DIM,)
    assert obs[0].item() == pytest.approx(math.log(5.0))          # d_hor = |(-3, 4)| = 5
    assert obs[1].item() == pytest.approx(1.0)                    # d_z = 3 - 2
    assert obs[2:5].tolist() == pytest.approx([-3 / math.sqrt(26), 4 / math.sqrt(26), 1 / math.sqrt(26)])
    assert obs[5:8].tolist() == pytest.approx([1.0, 2.0, 0.5])
    assert obs[10].item() == pytest.approx(math.atan2(28.0, 0.0))  # reset faces the goal: yaw = 90 deg


def test_progress_reward_terms_equal_hand_computed_values(rt):
    from cmrl_ti.task import navigation

    rc = RewardConfig()
    w = make_world()
    # Drone at (3, 25, 2), goal (0, 29, 3); yaw 0 (facing +x), level; velocity (-1, 4, 0): v_hor = sqrt(17).
    w.pos_w[0] = torch.tensor([3.0, 25.0, 2.0])
    w.vel_w[0] = torch.tensor([-1.0, 4.0, 0.0])
    w.euler_rad[0] = torch.tensor([0.0, 0.0, 0.0])
    w.omega_b[0] = torch.tensor([0.3, 0.0, 0.4])                  # |omega| = 0.5
    terms = {k: v.item() for k, v in navigation.progress_terms(w, rc).items()}
    v_hor = math.sqrt(17.0)
    d_norm = [-3 / math.sqrt(26), 4 / math.sqrt(26), 1 / math.sqrt(26)]
    v_norm = [-1 / v_hor, 4 / v_hor, 0.0]
    expected = {
        "distance": -0.01 * math.log(5.0),
        "vertical": -0.002 * 1.0,
        "speed": -0.001 * (v_hor - 3.0) * v_hor,
        "direction": -0.003 * sum(abs(a - b) for a, b in zip(d_norm, v_norm)),
        "angular": -0.005 * 0.5,
        # body frame at yaw 0 = world: v_x^B = -1 (backward), v_y^B = 4 (lateral): |4| + max(0, 1) = 5
        "lateral": -0.0005 * 5.0,
    }
    assert terms == pytest.approx(expected, rel=1e-5)
    total = navigation.compute_reward(w, torch.tensor([dynamics.EVENT_NONE], dtype=torch.int32), rc).item()
    assert total == pytest.approx(sum(expected.values()), rel=1e-5)


def test_speed_term_is_zero_below_the_limit_and_log_distance_is_floored(rt):
    from cmrl_ti.task import navigation

    rc = RewardConfig()
    w = make_world()
    w.pos_w[0] = torch.tensor([0.0, 29.0, 3.0])  # exactly at the goal: log is evaluated at the floor
    w.vel_w[0] = torch.tensor([0.0, 2.9, 0.0])
    terms = navigation.progress_terms(w, rc)
    assert terms["speed"].item() == 0.0
    assert terms["distance"].item() == pytest.approx(-0.01 * math.log(rc.min_log_distance_m))


def test_distance_floor_stops_paying_for_lingering_near_the_goal(rt):
    from cmrl_ti.task import navigation

    table1, floored = RewardConfig(), RewardConfig(distance_floor_m=1.0)
    w = make_world()  # goal at (0, 29, 3)
    for y, dz in ((28.5, 0.0), (29.0, 0.45), (28.2, 0.3)):  # inside 1 m, just outside the arrival sphere
        w.pos_w[0] = torch.tensor([0.0, y, 3.0 + dz])
        assert navigation.progress_terms(w, table1)["distance"].item() > 0  # Table 1 pays for hovering here
        assert navigation.progress_terms(w, floored)["distance"].item() == 0.0
    state_before = navigation.observation(w, table1)
    assert torch.equal(navigation.observation(w, floored), state_before)  # the observation keeps its log
    w.pos_w[0] = torch.tensor([3.0, 24.0, 3.0])  # farther than 1 m: Table 1 unchanged
    assert (navigation.progress_terms(w, floored)["distance"].item()
            == navigation.progress_terms(w, table1)["distance"].item() < 0)
    with pytest.raises(ValueError, match="distance_floor_m"):
        RewardConfig(distance_floor_m=0.0)


def test_approach_envelope_penalises_only_speed_above_the_braking_curve(rt):
    from cmrl_ti.task import navigation

    w = make_world()
    w.pos_w[0] = torch.tensor([0.0, 27.0, 3.0])  # 2 m short of the goal (0, 29, 3)
    w.vel_w[0] = torch.tensor([0.0, 3.5, 0.0])
    assert "approach" not in navigation.progress_terms(w, RewardConfig())  # Table 1: off
    rc = RewardConfig(approach_decel_mps2=1.0, approach_speed_mps=1.0, lambda_approach=-0.01)
    v_cap = 1.0 + math.sqrt(2.0 * 1.0 * 2.0)
    assert navigation.progress_terms(w, rc)["approach"].item() == pytest.approx(-0.01 * (3.5 - v_cap) * 3.5)
    w.vel_w[0] = torch.tensor([0.0, v_cap - 0.1, 0.0])  # under the curve: no cost
    assert navigation.progress_terms(w, rc)["approach"].item() == 0.0
    w.pos_w[0] = torch.tensor([0.0, 19.0, 3.0])  # 10 m out the curve allows 5.5 m/s
    w.vel_w[0] = torch.tensor([0.0, 5.0, 0.0])
    assert navigation.progress_terms(w, rc)["approach"].item() == 0.0
    with pytest.raises(ValueError, match="approach_decel_mps2"):
        RewardConfig(approach_decel_mps2=-1.0)


@pytest.mark.parametrize("event,value", [(dynamics.EVENT_ARRIVE, 0.0), (dynamics.EVENT_COLLISION, -10.0),
                                         (dynamics.EVENT_EXCEED, -10.0), (dynamics.EVENT_DIVERGED, 0.0)])
def test_terminal_rewards_follow_the_paper_table(rt, event, value):
    from cmrl_ti.task import navigation

    w = make_world()
    r = navigation.compute_reward(w, torch.tensor([event], dtype=torch.int32), RewardConfig())
    assert r.item() == value


def make_env(n=4, max_episode_s=100.0, cylinders=(), **kw):
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.task.vec_env import CmrlVecEnv

    cfg = Config(scene=SceneConfig(randomize_endpoints=False), episode=EpisodeConfig(max_episode_s=max_episode_s),
                 num_envs=n)
    return CmrlVecEnv(cfg, pack_scenes([make_scene(list(cylinders))]), **kw)


def test_vec_env_resets_inside_step_and_reports_outcomes(rt):
    env = make_env(n=3, cylinders=[[0.0, 4.0, 0.3]])
    obs = env.get_observations()
    assert set(obs.keys()) == {"policy", "critic"}
    assert obs["policy"].shape == (3, 14)
    # Env 0 flies straight into the pole at (0, 4), env 1 and 2 hover.
    actions = torch.zeros(3, 4)
    actions[0, 0] = 1.0
    for _ in range(30):
        obs, rew, dones, extras = env.step(actions)
        if dones[0]:
            break
    assert dones.tolist() == [1, 0, 0]
    assert rew[0].item() == -10.0
    assert extras["time_outs"].tolist() == [0.0, 0.0, 0.0]
    assert extras["log"]["Episode/collision_rate"].tolist() == [1.0]
    assert extras["log"]["Episode/arrive_rate"].tolist() == [0.0]
    # Auto-reset: env 0 is back at the start with zero velocity and a fresh episode counter.
    assert env.world.pos_w[0].tolist() == pytest.approx([0.0, 1.0, 3.0])
    assert env.episode_length_buf[0].item() == 0
    assert env.outcome_counts["collision"] == 1


def test_vec_env_truncates_on_time_limit(rt):
    env = make_env(n=2, max_episode_s=0.5)
    for _ in range(5):
        _, _, dones, extras = env.step(torch.zeros(2, 4))
    assert dones.tolist() == [1, 1]
    assert extras["time_outs"].tolist() == [1.0, 1.0]
    assert extras["log"]["Episode/timeout_rate"].tolist() == [1.0, 1.0]


def test_nan_state_ends_the_episode_and_never_reaches_the_learner(rt):
    env = make_env(n=2)
    env.world.vel_w[1] = float("nan")
    obs, rew, dones, extras = env.step(torch.zeros(2, 4))
    assert dones.tolist() == [0, 1]
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
    assert extras["log"]["Episode/diverged_rate"].tolist() == [1.0]
    assert extras["time_outs"].tolist() == [0.0, 1.0]  # bootstrapped, not learned as a terminal
    assert torch.isfinite(env.world.vel_w).all()


def test_flat_depth_feature_slot(rt):
    from cmrl_ti.task.vec_env import FlatDepthFeatures

    env = make_env(n=2, features=FlatDepthFeatures(64, 64, 10.0))
    obs = env.get_observations()["policy"]
    assert obs.shape == (2, 14 + 64 * 64)
    assert obs[:, 14:].max().item() <= 1.0 and obs[:, 14:].min().item() > 0.0
    assert torch.equal(obs[:, 14:], env.depth_m.reshape(2, -1) / 10.0)


def runner_cfg():
    return {
        "num_steps_per_env": 8,
        "save_interval": 50,
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "actor": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True,
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.5}},
        "critic": {"class_name": "MLPModel", "hidden_dims": [32, 32], "activation": "elu", "obs_normalization": True},
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 2, "num_mini_batches": 2, "learning_rate": 1e-3},
    }


def test_vec_env_drives_rsl_rl_on_policy_runner(rt, tmp_path):
    from rsl_rl.runners import OnPolicyRunner

    env = make_env(n=8, max_episode_s=1.0, cylinders=[[0.0, 6.0, 0.2]])
    runner = OnPolicyRunner(env, runner_cfg(), log_dir=str(tmp_path), device="cpu")
    before = [p.detach().clone() for p in runner.alg.actor.parameters()]
    runner.learn(num_learning_iterations=2)
    after = list(runner.alg.actor.parameters())
    assert runner.current_learning_iteration == 1
    assert any(not torch.equal(a, b) for a, b in zip(before, after))
    assert any(p.name.startswith("model_") for p in tmp_path.iterdir())


def test_frozen_encoder_plugs_into_the_feature_slot(rt):
    from cmrl_ti.represent.encoder import FrozenEncoder

    enc = FrozenEncoder.random(64, 64, 10.0, seed=0)
    env = make_env(n=3, max_episode_s=0.3, features=enc)
    obs = env.get_observations()["policy"]
    assert obs.shape == (3, 14 + enc.feature_dim) and enc.feature_dim == 256
    first = obs[:, 14:].clone()
    obs, _, dones, _ = env.step(torch.zeros(3, 4))
    assert not torch.equal(obs["policy"][:, 14:], first)  # the memory moved on
    for _ in range(2):
        obs, _, dones, _ = env.step(torch.zeros(3, 4))
    assert dones.tolist() == [1, 1, 1]
    # After the auto-reset the memory restarted: features equal the very first ones (same start, same view).
    assert torch.allclose(obs["policy"][:, 14:], first, atol=1e-6)


def test_memory_swap_replaces_only_memory_columns_with_another_rows():
    """MemorySwap: about p of the rows get another row's LSTM columns; the current-frame columns stay."""
    from cmrl_ti.task.vec_env import MemorySwap

    class Rows:  # features[i] = [i, i, 1000 + i, 1000 + i]: columns 2-3 play the memory
        feature_dim, memory_columns = 4, slice(2, 4)

        def __call__(self, depth_m, reset, state=None):
            i = torch.arange(depth_m.shape[0], dtype=torch.float32)[:, None]
            return torch.cat([i, i, 1000 + i, 1000 + i], dim=1)

    n, depth, reset = 4000, torch.zeros(4000, 2, 2), torch.zeros(4000, dtype=torch.bool)
    torch.manual_seed(0)
    feats = MemorySwap(Rows(), 0.3)(depth, reset)
    own = torch.arange(n, dtype=torch.float32)
    assert torch.equal(feats[:, 0], own) and torch.equal(feats[:, 1], own)
    swapped = feats[:, 2] != 1000 + own
    assert abs(swapped.float().mean().item() - 0.3) < 4 * (0.3 * 0.7 / n) ** 0.5
    assert torch.equal(feats[:, 2], feats[:, 3])  # a donor's whole memory, not a mix of rows
    donors = feats[swapped, 2] - 1000
    assert bool(((donors >= 0) & (donors < n) & (donors == donors.round())).all())
    torch.manual_seed(1)
    assert torch.equal(MemorySwap(Rows(), 0.0)(depth, reset), Rows()(depth, reset))
    Rows.memory_columns = None  # a memoryless encoder: nothing to swap
    assert torch.equal(MemorySwap(Rows(), 0.5)(depth, reset), Rows()(depth, reset))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        MemorySwap(Rows(), 1.0)


def test_memory_hold_gives_the_batch_mean_memory_and_leaves_the_swaps_drawn_as_before():
    """MemorySwap's hold: about ``hold`` of the rows get the batch's mean LSTM columns, the swapped rows are the
    ones a swap-only run draws, and the current-frame columns stay every row's own."""
    from cmrl_ti.task.vec_env import MemorySwap

    class Rows:  # features[i] = [i, 1000 + i, 2000 + 2 i]: columns 1-2 play the memory
        feature_dim, memory_columns = 3, slice(1, 3)

        def __call__(self, depth_m, reset, state=None):
            i = torch.arange(depth_m.shape[0], dtype=torch.float32)[:, None]
            return torch.cat([i, 1000 + i, 2000 + 2 * i], dim=1)

    n, depth, reset = 4000, torch.zeros(4000, 2, 2), torch.zeros(4000, dtype=torch.bool)
    own = Rows()(depth, reset)
    torch.manual_seed(3)
    swap_only = MemorySwap(Rows(), 0.3)(depth, reset)
    torch.manual_seed(3)
    feats = MemorySwap(Rows(), 0.3, hold=0.2)(depth, reset)
    assert torch.equal(feats[:, 0], own[:, 0])
    held = (feats[:, 1:] == own[:, 1:].mean(dim=0)).all(dim=1)
    assert abs(held.float().mean().item() - 0.2) < 4 * (0.2 * 0.8 / n) ** 0.5
    swapped = (swap_only[:, 1] != own[:, 1])
    assert not bool((held & swapped).any())  # a row is swapped or held, not both
    assert torch.equal(feats[~held], swap_only[~held])  # the same swaps, from the same donors
    assert torch.equal(feats[~held & ~swapped], own[~held & ~swapped])
    with pytest.raises(ValueError, match="sum"):
        MemorySwap(Rows(), 0.5, hold=0.5)


def test_memory_gain_holds_per_episode_and_redraws_at_reset():
    """MemorySwap's gain range: each row's memory columns are ``mean + g (m - mean)`` with one ``g`` per episode,
    drawn in the range, kept across steps and redrawn only where an episode restarts."""
    from cmrl_ti.task.vec_env import MemorySwap

    class Rows:  # features[i] = [i, 1000 + i, 2000 + 2 i]: columns 1-2 play the memory
        feature_dim, memory_columns = 3, slice(1, 3)

        def __call__(self, depth_m, reset, state=None):
            i = torch.arange(depth_m.shape[0], dtype=torch.float32)[:, None]
            return torch.cat([i, 1000 + i, 2000 + 2 * i], dim=1)

    n, depth = 1000, torch.zeros(1000, 2, 2)
    own = Rows()(depth, None)
    mean = own[:, 1:].mean(dim=0)
    torch.manual_seed(0)
    swap = MemorySwap(Rows(), 0.0, gain_range=(0.25, 0.75))
    first = swap(depth, torch.ones(n, dtype=torch.bool))
    assert torch.equal(first[:, 0], own[:, 0])  # the current-frame column is untouched
    gain = (first[:, 1:] - mean) / (own[:, 1:] - mean)
    assert torch.allclose(gain[:, 0], gain[:, 1], atol=1e-4)  # one gain for the whole memory of a row
    assert float(gain.min()) >= 0.25 - 1e-4 and float(gain.max()) <= 0.75 + 1e-4
    assert float(gain[:, 0].std()) > 0.1  # drawn, not one constant
    restart = torch.zeros(n, dtype=torch.bool)
    restart[:10] = True
    second = swap(depth, restart)
    assert torch.equal(second[10:], first[10:])  # kept through the episode
    assert not torch.equal(second[:10], first[:10])  # redrawn where it restarted
    with pytest.raises(ValueError, match="gain range"):
        MemorySwap(Rows(), 0.0, gain_range=(0.5, 1.5))


def test_encoder_memory_columns_follow_the_readout():
    from cmrl_ti.represent.encoder import FrozenEncoder

    enc = FrozenEncoder.random(32, 32, 10.0, seed=0, latent_dim=8, hidden_dim=16)
    assert enc.memory_columns == slice(0, 16)
    assert enc.with_memory_features("latent_both").memory_columns == slice(8, 24)
    assert FrozenEncoder(enc.vae, None, variant="carl", max_range_m=10.0).memory_columns is None
