"""The training pipeline on a tiny configuration: stages, shared artifacts, resume, seeding, export, ONNX."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cmrl_ti.agent.base import PolicyError
from cmrl_ti.agent.loading import load_policy
from cmrl_ti.agent.manifest import read_manifest
from cmrl_ti.config.io import load_config

TINY = [
    "num_envs=8", "camera.width_px=32", "camera.height_px=32", "scene.pool_size=4", "episode.max_episode_s=5.0",
    "represent.vae.latent_dim=8", "represent.vae.max_epochs=1", "represent.vae.batch_size=16",
    "represent.memory.hidden_dim=16", "represent.memory.max_epochs=1", "represent.memory.sequence_length=12",
    "represent.memory.horizon_steps=4", "represent.memory.batch_size=8",
    "train.ppo.actor_hidden_dims=[16]", "train.ppo.critic_hidden_dims=[16]", "train.ppo.num_steps_per_env=4",
    "train.ppo.num_mini_batches=2", "train.ppo.num_learning_epochs=1",
    "train.initial.max_iterations=2", "train.initial.eval_every=1", "train.initial.checkpoint_every=1",
    "train.final.max_iterations=2", "train.final.eval_every=1", "train.final.checkpoint_every=1",
    "train.collect_episodes=4", "train.collect_envs=4",
    "train.calibrate.gains=[1.0,0.5]", "train.calibrate.repetitions=1", "train.calibrate.flights=2",
    "train.calibrate.z=100",
]
"""Few environments, 32 x 32 images, two PPO iterations, one VAE / LSTM epoch; the calibration flies two gains
on 8 flights and, at z = 100, keeps gain 1 (the other tests fold chosen gains)."""


def tiny_cfg(*extra: str):
    return load_config(None, TINY + list(extra))


def small_eval_plan(cfg):
    from cmrl_ti.evaluate.protocol import build_plan, make_protocol

    return build_plan(make_protocol("training", seed=5, repetitions=2, flights=2), cfg, workers=1)


@pytest.fixture(scope="module")
def cmrl_run(rt, tmp_path_factory):
    """One tiny CMRL pipeline run (all six stages)."""
    from cmrl_ti.train.pipeline import Pipeline

    root = tmp_path_factory.mktemp("train")
    cfg = tiny_cfg()
    pipe = Pipeline(cfg, "cmrl", root / "runs" / "cmrl", export_dir=root / "policies" / "cmrl",
                    device=rt.torch_device, progress=False, log=lambda s: None)
    pipe._eval_plan = small_eval_plan(cfg)
    run = pipe.run()
    return root, cfg, pipe, run


def test_every_stage_produces_loadable_artifacts(cmrl_run):
    from cmrl_ti.represent.dataset import load_dataset
    from cmrl_ti.represent.memory import load_memory
    from cmrl_ti.represent.vae import load_vae
    from cmrl_ti.train.curves import read_curve

    root, _cfg, pipe, run = cmrl_run
    assert list(run["stages"]) == ["initial", "collect", "represent", "refit", "final", "calibrate", "export"]
    assert run["stages"]["refit"]["off"]  # the refit round is off by default
    for name in ("initial", "dataset", "vae-ca", "lstm-ca"):
        assert (pipe.shared(name) / "stage.json").is_file(), name
    ds = load_dataset(pipe.shared("dataset") / "data")
    assert ds.episodes == 4 and ds.raw_m.shape[1:] == (32, 32)
    vae, meta = load_vae(pipe.shared("vae-ca") / "vae.pt")
    assert meta["target"] == "ca" and vae.latent_dim == 8
    memory, _ = load_memory(pipe.shared("lstm-ca") / "memory.pt")
    assert memory.hidden_dim == 16
    assert pipe.initial_policy().encoder.variant == "random"
    curve = read_curve(root / "runs" / "cmrl" / "curve.csv")
    assert [r["iteration"] for r in curve] == [0, 1, 2]
    assert curve[-1]["env_steps"] == 2 * 4 * 8


def test_exported_folder_has_manifest_and_flies(cmrl_run, rt):
    from cmrl_ti.evaluate.flights import fly
    from cmrl_ti.sim.plans import plan_for_scene
    from cmrl_ti.sim.scene import generate_scene
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.sim.world import World

    root, cfg, _, _ = cmrl_run
    folder = root / "policies" / "cmrl"
    manifest = read_manifest(folder)
    assert manifest["kind"] == "actor" and manifest["variant"] == "cmrl" and manifest["profile"] == "cpu"
    assert set(manifest["stage_wall_s"]) == {"initial", "collect", "represent", "final", "calibrate"}
    assert manifest["seed"] == 0 and manifest["machine"]["cpu_count"] >= 1 and "git_revision" in manifest
    assert set(manifest["stage_git_revisions"]) >= {"run", "initial", "collect", "represent", "final"}
    assert manifest["onnx_check"]["onnx_max_abs_diff"] <= 1e-4
    assert {"policy.onnx", "encoder/encoder.pt", "actor.pt", "config.yaml", "curve.csv"} <= set(manifest["files"])
    assert sum(f.stat().st_size for f in folder.rglob("*") if f.is_file()) < 5e6
    policy = load_policy(str(folder), cfg, rt.torch_device)
    scene = generate_scene("nominal", 4.0, 3)
    plan = plan_for_scene(scene, cfg, flights=3, seed=1)
    world = World(cfg, pack_scenes([scene]), num_envs=3)
    rec = fly(world, policy, start_m=torch.as_tensor(plan.start_m, dtype=torch.float32),
              goal_m=torch.as_tensor(plan.goal_m, dtype=torch.float32), max_steps=20)
    assert len(rec.outcome) == 3 and (rec.steps >= 1).all()


def test_second_variant_reuses_shared_stages(cmrl_run, rt):
    from cmrl_ti.train.pipeline import Pipeline

    root, cfg, first, _ = cmrl_run
    pipe = Pipeline(cfg, "carl", root / "runs" / "carl", export_dir=root / "policies" / "carl",
                    device=rt.torch_device, progress=False, log=lambda s: None)
    pipe._eval_plan = first._eval_plan
    run = pipe.run()
    assert run["stages"]["initial"]["skipped"] and run["stages"]["collect"]["skipped"]
    assert run["stages"]["represent"]["vae-ca"]["skipped"]
    assert read_manifest(root / "policies" / "carl")["variant"] == "carl"
    assert run["stages"]["calibrate"]["flights"] == 0  # no memory: nothing to calibrate
    assert read_manifest(root / "policies" / "carl")["calibration"]["gain"] == 1.0
    again = pipe.run()  # everything done: nothing retrained
    assert again["stages"]["final"]["skipped"]


def test_run_folder_of_another_variant_is_refused(cmrl_run, rt):
    from cmrl_ti.train.pipeline import Pipeline

    root, cfg, _, _ = cmrl_run
    pipe = Pipeline(cfg, "merl", root / "runs" / "cmrl", device=rt.torch_device, progress=False, log=lambda s: None)
    with pytest.raises(ValueError, match="variant 'cmrl'"):
        pipe.run()


def test_tampered_policy_file_fails_its_sha256_check(cmrl_run, tmp_path):
    import shutil

    root, cfg, _, _ = cmrl_run
    folder = tmp_path / "cmrl"
    shutil.copytree(root / "policies" / "cmrl", folder)
    data = bytearray((folder / "actor.pt").read_bytes())
    data[-10] ^= 0xFF
    (folder / "actor.pt").write_bytes(bytes(data))
    with pytest.raises(PolicyError, match=r"actor\.pt fails its sha256 check"):
        load_policy(str(folder), cfg)


def test_policy_for_another_profile_is_refused(cmrl_run):
    root, _, _, _ = cmrl_run
    with pytest.raises(PolicyError, match="pass --profile cpu"):
        load_policy(str(root / "policies" / "cmrl"), load_config(None, [], profile="paper"))


def test_plot_curves_writes_png(cmrl_run, tmp_path):
    from cmrl_ti.cli.main import main

    root, _, _, _ = cmrl_run
    out = tmp_path / "curves.png"
    assert main(["plot", "curves", str(root / "runs" / "cmrl"), str(root / "runs" / "carl"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["plot", "curves", str(tmp_path), "--out", str(out)]) == 2  # no curve.csv: a clean error


# ----------------------------------------------------------------------------------------------------------------------
# PPO trainer
# ----------------------------------------------------------------------------------------------------------------------


def _trainer(rt, out, cfg, iterations=4, plan=None):
    from cmrl_ti.config.train import PolicyStageConfig
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.sim.scene import generate_pool
    from cmrl_ti.sim.scene_batch import pack_scenes
    from cmrl_ti.train.ppo import PPOTrainer

    pool = pack_scenes(generate_pool(cfg, 2, 0))
    enc = FrozenEncoder.random(32, 32, 10.0, seed=1, latent_dim=8, hidden_dim=16)
    stage = PolicyStageConfig(max_iterations=iterations, eval_every=2, checkpoint_every=1)
    return PPOTrainer(cfg, stage, pool, enc, out, device=rt.torch_device, seed=3, eval_plan=plan)


def test_resume_continues_from_the_checkpoint_iteration(rt, tmp_path):
    cfg = tiny_cfg()
    plan = small_eval_plan(cfg)
    trainer = _trainer(rt, tmp_path, cfg, plan=plan)

    def interrupt(info):
        if info.iteration == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        trainer.run(interrupt)
    resumed = _trainer(rt, tmp_path, cfg, plan=plan)
    assert resumed.iteration == 3  # checkpoint_every=1: the last completed iteration
    assert [r["iteration"] for r in resumed.curve] == [0, 2]
    seen = []
    summary = resumed.run(lambda info: seen.append(info.iteration))
    assert seen == [4] and summary["iterations"] == 4
    assert [r["iteration"] for r in resumed.curve] == [0, 2, 4]


def test_same_seed_reproduces_the_same_training(rt, tmp_path):
    cfg = tiny_cfg()
    a, b = (_trainer(rt, tmp_path / k, cfg, iterations=2) for k in "ab")
    a.run(), b.run()
    for pa, pb in zip(a.actor().parameters(), b.actor().parameters()):
        assert torch.equal(pa, pb)


def test_actor_copy_matches_rsl_rl_deterministic_output(rt, tmp_path):
    from cmrl_ti.agent.actor import Actor

    trainer = _trainer(rt, tmp_path, tiny_cfg(), iterations=1)
    trainer.run()  # the normaliser has statistics now
    obs = trainer.env.get_observations()
    ref = trainer.runner.alg.get_policy()(obs)
    assert torch.allclose(Actor.from_rsl_rl(trainer.runner.alg.get_policy())(obs["policy"]), ref, atol=1e-6)


# ----------------------------------------------------------------------------------------------------------------------
# ONNX
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("memory", ["hidden", "latent_past", "latent_both", "latent_past_scan", None])
def test_onnx_equals_torch_on_recorded_inputs(rt, tmp_path, memory):
    from cmrl_ti.agent.actor import Actor
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.represent.memory import Memory
    from cmrl_ti.train.export import export_onnx, record_inputs, verify_onnx

    cfg = tiny_cfg()
    enc = FrozenEncoder.random(32, 32, 10.0, seed=2, latent_dim=8, hidden_dim=16)
    if memory is None:
        enc = FrozenEncoder(enc.vae, None, variant="carl", max_range_m=10.0)
    else:
        if memory.endswith("_scan"):  # an LSTM that reads the ego-motion too, with a scan head of 6 rays
            torch.manual_seed(3)
            enc = FrozenEncoder(enc.vae, Memory(8, 16, scan_bins=6, ego_motion=True), variant="random",
                                max_range_m=10.0)
        enc = enc.with_memory_features(memory)
        assert enc.feature_dim == {"hidden": 16, "latent_past": 2 * 8, "latent_both": 3 * 8,
                                   "latent_past_scan": 2 * 8 + 6}[memory]
    torch.manual_seed(0)
    actor = Actor(14 + enc.feature_dim, (16, 16))
    actor.obs_mean.normal_()
    depth, state = record_inputs(cfg, enc, actor, steps=12, flights=3)
    assert depth.shape == (12, 3, 32, 32) and state.shape == (12, 3, 14)
    path = tmp_path / "p.onnx"
    export_onnx(path, enc, actor)
    assert verify_onnx(path, enc, actor, depth, state) <= 1e-4
    with torch.no_grad():  # the check can fail: a changed actor no longer matches the exported graph
        actor.mlp[0].weight.add_(0.1)
    assert verify_onnx(path, enc, actor, depth, state) > 1e-3


# ----------------------------------------------------------------------------------------------------------------------
# The command, killed and restarted
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_killed_command_resumes_when_run_again(tmp_path):
    sets = [a for s in TINY if not s.startswith("train.final.max_iterations")
            for a in ("--set", s)] + ["--set", "train.final.max_iterations=30"]
    cmd = [sys.executable, "-m", "cmrl_ti.cli.main", "train", "--variant", "vanilla", "--out", str(tmp_path / "runs" / "v"),
           "--export", str(tmp_path / "pol"), "--threads", "1", "--no-progress", *sets]
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache")}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    ckpt = tmp_path / "runs" / "v" / "final" / "checkpoint.pt"
    deadline = time.time() + 240
    while not ckpt.is_file() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(1.0)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt.is_file(), "the final stage never wrote a checkpoint"
    done = torch.load(ckpt, weights_only=False)["iteration"]
    assert 1 <= done < 30
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"resuming from iteration {done}" in out.stdout
    summary = json.loads(out.stdout[out.stdout.index("{"):])
    assert summary["variant"] == "vanilla"
    assert read_manifest(tmp_path / "pol")["variant"] == "vanilla"
    assert Path(tmp_path / "runs" / "v" / "curve.csv").read_text().count("\n") == 32  # header + iterations 0..30


# ----------------------------------------------------------------------------------------------------------------------
# torchrun: two CPU ranks (Gloo), rsl-rl's distributed PPO
# ----------------------------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_torchrun_with_two_cpu_ranks_trains_one_policy(tmp_path):
    sets = [a for s in TINY for a in ("--set", s)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "cmrl_ti.cli.main", "train", "--variant", "vanilla", "--out", str(tmp_path / "runs" / "v"),
           "--export", str(tmp_path / "pol"), "--threads", "1", "--no-progress", *sets]
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, (out.stdout + out.stderr)[-3000:]
    assert out.stdout.count('"variant": "vanilla"') == 1  # rank 0 alone reports
    assert read_manifest(tmp_path / "pol")["variant"] == "vanilla"
    run = json.loads((tmp_path / "runs" / "v" / "run.json").read_text())
    assert run["world_size"] == 2
    ckpt = torch.load(tmp_path / "runs" / "v" / "final" / "checkpoint.pt", weights_only=False)
    assert ckpt["world_size"] == 2 and ckpt["iteration"] == 2
    a, b = ckpt["parameter_checksums"]
    assert a == b  # gradients were averaged: both ranks hold the same networks
    r0, r1 = ckpt["rng_ranks"]
    assert not torch.equal(r0["world"], r1["world"])  # ... though each rank flew its own episodes (own seed)
    # 8 environments split 4 + 4: an iteration is still 4 steps x 8 environments
    curve = (tmp_path / "runs" / "v" / "curve.csv").read_text().splitlines()
    assert curve[-1].split(",")[1] == str(2 * 4 * 8)


def test_environments_split_evenly_across_ranks_or_not_at_all():
    from cmrl_ti.train.distributed import Ranks, split_envs

    assert split_envs(512, Ranks(world_size=4, rank=3, local_rank=3)) == 128
    with pytest.raises(ValueError, match="multiple of 3"):
        split_envs(512, Ranks(world_size=3))


def test_select_best_picks_the_highest_validation_success_ties_to_later():
    from cmrl_ti.train.ppo import select_best

    curve = [{"iteration": i, "success_mean": s} for i, s in
             zip((0, 25, 50, 75, 100, 125), (0.0, 0.6, 0.95, 0.9, 0.95, 0.7))]
    assert curve[select_best(curve)]["iteration"] == 100
    assert select_best(curve[:3]) == 2 and select_best([]) is None


def test_final_stage_exports_the_best_evaluated_actor(cmrl_run):
    import csv

    _, _, pipe, run = cmrl_run
    final = run["stages"]["final"]
    with open(pipe.out_dir / "curve.csv") as f:
        curve = [{"iteration": int(r["iteration"]), "success_mean": float(r["success_mean"])} for r in csv.DictReader(f)]
    from cmrl_ti.train.ppo import select_best

    chosen = curve[select_best(curve)]
    assert final["best_iteration"] == chosen["iteration"] and final["best_success_mean"] == chosen["success_mean"]
    folder = pipe.out_dir / "final" / "best" / f"iteration-{chosen['iteration']:05d}"
    assert (pipe.out_dir / "final" / "actor.pt").read_bytes() == (folder / "actor.pt").read_bytes()


def _memory_weights(folder: Path) -> tuple[torch.Tensor, torch.Tensor, slice]:
    """First-layer weights of a policy folder's (or run folder's final) actor: memory columns, the others."""
    from cmrl_ti.agent.actor import Actor
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.train.calibrate import memory_inputs

    cfg = tiny_cfg()
    encoder = FrozenEncoder.load(folder / "encoder", camera=cfg.camera)
    actor_dir = folder / "final" if (folder / "final").is_dir() else folder
    w = Actor.load(actor_dir / "actor.pt", actor_dir / "actor.json").mlp[0].weight
    cols = memory_inputs(encoder)
    keep = torch.ones(w.shape[1], dtype=torch.bool)
    keep[cols] = False
    return w[:, cols], w[:, keep], cols


def test_calibrate_stage_flies_each_gain_and_exports_the_chosen_one(cmrl_run):
    root, _cfg, pipe, run = cmrl_run
    cal = run["stages"]["calibrate"]
    assert set(cal["failures"]) == {"1.0", "0.5"} and cal["flights"] == 8 and cal["gain"] == 1.0
    assert all(0 <= f <= 8 for f in cal["failures"].values())
    saved = json.loads((pipe.out_dir / "calibrate" / "gains.json").read_text())
    assert saved["failures"] == cal["failures"]  # each gain saved as it was flown
    assert read_manifest(root / "policies" / "cmrl")["calibration"]["gain"] == cal["gain"]
    trained_mem, trained_rest, cols = _memory_weights(pipe.out_dir)
    exported_mem, exported_rest, _ = _memory_weights(root / "policies" / "cmrl")
    assert cols.stop - cols.start == 8  # latent_now: the head's 8 latents after mu_t
    assert torch.equal(exported_mem, trained_mem) and torch.equal(exported_rest, trained_rest)  # gain 1


def test_new_calibration_settings_redo_only_calibrate_and_export(cmrl_run, rt, tmp_path, monkeypatch):
    import shutil

    from cmrl_ti.train import calibrate as calibrate_module

    _root, _, first, first_run = cmrl_run
    out = tmp_path / "cmrl"
    shutil.copytree(first.out_dir, out)
    trained_mem, trained_rest, _ = _memory_weights(out)
    # Another z, the same flights: the saved counts are reused, nothing is flown again. A rule that takes the
    # smallest gain makes the flown choice fold a gain below 1.
    monkeypatch.setattr(calibrate_module, "choose_gain", lambda failures, z: min(failures))
    lines = []
    pipe = _pipeline_beside(tiny_cfg("train.calibrate.z=0"), out, tmp_path / "policy", first, rt, log=lines.append)
    run = pipe.run()
    assert all(run["stages"][s]["skipped"] for s in ("initial", "collect", "final"))
    cal = run["stages"]["calibrate"]
    assert not cal.get("skipped") and cal["gain"] == 0.5
    assert cal["failures"] == first_run["stages"]["calibrate"]["failures"]
    assert not [line for line in lines if "flights failed" in line]
    exported_mem, exported_rest, _ = _memory_weights(tmp_path / "policy")
    torch.testing.assert_close(exported_mem, 0.5 * trained_mem)
    assert torch.equal(exported_rest, trained_rest)
    # One gain: taken without flying.
    pipe = _pipeline_beside(tiny_cfg("train.calibrate.gains=[0.25]"), out, tmp_path / "policy", first, rt)
    assert pipe.run()["stages"]["calibrate"]["gain"] == 0.25
    torch.testing.assert_close(_memory_weights(tmp_path / "policy")[0], 0.25 * trained_mem)
    assert pipe.run()["stages"]["calibrate"]["skipped"]  # same settings, same actor: kept


def test_interrupted_calibration_resumes_without_reflying_saved_gains(cmrl_run, rt, tmp_path):
    import shutil

    _, cfg, first, _ = cmrl_run
    out = tmp_path / "cmrl"
    shutil.copytree(first.out_dir, out)
    stage = json.loads((out / "calibrate" / "stage.json").read_text())
    (out / "calibrate" / "stage.json").unlink()  # killed after gain 1 was flown and saved
    saved = json.loads((out / "calibrate" / "gains.json").read_text())
    (out / "calibrate" / "gains.json").write_text(json.dumps({"key": saved["key"], "failures": {"1.0": 99}}))
    lines = []
    run = _pipeline_beside(cfg, out, tmp_path / "policy", first, rt, log=lines.append).run()
    cal = run["stages"]["calibrate"]
    assert cal["failures"]["1.0"] == 99 and cal["failures"]["0.5"] == stage["failures"]["0.5"]  # 0.5 flown again
    assert [line.split(":")[1] for line in lines if "flights failed" in line] == [" memory gain 0.5"]


def _pipeline_beside(cfg, out, export, first, rt, log=lambda s: None):
    """A pipeline on ``out`` sharing ``first``'s stages 1-3 and its periodic-check flights."""
    from cmrl_ti.train.pipeline import Pipeline

    pipe = Pipeline(cfg, "cmrl", out, export_dir=export, shared_dir=first.shared_dir, device=rt.torch_device,
                    progress=False, log=log)
    pipe._eval_plan = first._eval_plan
    return pipe


def test_calibrate_command_recalibrates_an_exported_policy_once(cmrl_run, rt, tmp_path):
    from cmrl_ti.train.calibrate import calibrate_policy

    root, _, _, _ = cmrl_run
    src = root / "policies" / "cmrl"  # exported at gain 1 (TINY's z)
    out = calibrate_policy(src, tmp_path / "cal", tiny_cfg("train.calibrate.gains=[0.5]"), progress=False,
                           log=lambda s: None)
    assert out["gain"] == 0.5 and out["onnx_max_abs_diff"] <= 1e-4
    manifest = read_manifest(tmp_path / "cal")
    assert manifest["calibration"]["gain"] == 0.5 and "calibrate" in manifest["stage_wall_s"]
    assert manifest["training"] == read_manifest(src)["training"]
    before, rest_before, _ = _memory_weights(src)
    after, rest_after, _ = _memory_weights(tmp_path / "cal")
    torch.testing.assert_close(after, 0.5 * before)
    assert torch.equal(rest_after, rest_before)
    with pytest.raises(ValueError, match="already calibrated"):
        calibrate_policy(tmp_path / "cal", tmp_path / "again", tiny_cfg(), progress=False)


def test_ensemble_command_joins_seeds_on_one_encoder(cmrl_run, rt, tmp_path):
    """Two members on one encoder (the export and a copy at gain 0.5) -> one folder flying their mean action."""
    from cmrl_ti.agent.actor import Actor
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.train.calibrate import calibrate_policy
    from cmrl_ti.train.ensemble import check_members, ensemble_policy
    from cmrl_ti.train.export import export_policy

    root, cfg, _, _ = cmrl_run
    first = root / "policies" / "cmrl"
    second = tmp_path / "half"
    calibrate_policy(first, second, tiny_cfg("train.calibrate.gains=[0.5]"), progress=False, log=lambda s: None)
    out = ensemble_policy([first, second], tmp_path / "ens", cfg)
    assert out["member_gains"] == [1.0, 0.5] and out["onnx_max_abs_diff"] <= 1e-4
    manifest = read_manifest(tmp_path / "ens")
    assert [m["folder"] for m in manifest["training"]["ensemble"]] == [str(first), str(second)]
    assert manifest["stage_wall_s"]["final"] == 2 * read_manifest(first)["stage_wall_s"]["final"]
    members = [Actor.load(f / "actor.pt", f / "actor.json") for f in (first, second)]
    joined = Actor.load(tmp_path / "ens" / "actor.pt", tmp_path / "ens" / "actor.json")
    x = joined.obs_mean + torch.randn(500, joined.obs_dim)
    with torch.no_grad():
        torch.testing.assert_close(joined(x), (members[0](x) + members[1](x)) / 2, atol=1e-5, rtol=1e-5)
    assert load_policy(str(tmp_path / "ens"), cfg, rt.torch_device) is not None
    with pytest.raises(ValueError, match="already calibrated"):  # a member's gain is folded in already
        calibrate_policy(tmp_path / "ens", tmp_path / "again", tiny_cfg(), progress=False)
    # another encoder (one weight changed) cannot join
    encoder = FrozenEncoder.load(first / "encoder", camera=cfg.camera)
    with torch.no_grad():
        next(encoder.vae.parameters()).add_(0.01)
    export_policy(tmp_path / "other", encoder, members[0], cfg, variant="cmrl", curve=first / "curve.csv",
                  stage_wall_s={}, summary={})
    with pytest.raises(ValueError, match="different encoders"):
        check_members([first, tmp_path / "other"])
    with pytest.raises(ValueError, match="named twice"):
        check_members([first, first])


def test_final_stage_pool_uses_its_own_density_range(rt, tmp_path):
    """Stages 1-2 fly scene.radius_range_m; the final stage flies train.final_radius_range_m (nominal sizes)."""
    from cmrl_ti.train.pipeline import Pipeline

    cfg = load_config(None, ["scene.pool_size=12", "train.final_radius_range_m=[1.6,2.0]"])
    pipe = Pipeline(cfg, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False)
    first = [s.radius_m for s in pipe.pool().scenes]
    final = [s.radius_m for s in pipe.final_pool().scenes]
    assert min(first) >= 2.0 and max(first) <= 4.0 and max(first) > 2.0
    assert min(final) >= 1.6 and max(final) <= 2.0
    assert all(s.preset == "nominal" for s in pipe.final_pool().scenes)
    no_departure = ["scene.pool_size=12", "train.final_radius_range_m=null", "train.final_rows.fraction=0"]
    same = Pipeline(load_config(None, no_departure), "cmrl", tmp_path / "run2", device=rt.torch_device, progress=False)
    assert same.final_pool() is same.pool()


def test_final_stage_pool_gets_pole_rows_and_stages_1_2_do_not(rt, tmp_path):
    """train.final_rows reaches the final pool only; the stage keys (shared stages 1-3) do not depend on it."""
    from cmrl_ti.train.pipeline import Pipeline, stage_keys

    rows = ["train.final_rows.fraction=0.3", "train.final_rows.scene_share=1.0"]
    cfg = load_config(None, ["scene.pool_size=6", "train.final_radius_range_m=null", *rows])
    pipe = Pipeline(cfg, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False)
    plain = load_config(None, ["scene.pool_size=6", "train.final_radius_range_m=null", "train.final_rows.fraction=0"])
    assert stage_keys(cfg) == stage_keys(plain)
    first, final = pipe.pool().scenes, pipe.final_pool().scenes
    assert first == Pipeline(plain, "cmrl", tmp_path / "run2", device=rt.torch_device, progress=False).pool().scenes
    assert [s.radius_m for s in final] == [s.radius_m for s in first]  # same densities, rows added
    assert sum(s.num_cylinders for s in final) > sum(s.num_cylinders for s in first)


def test_final_endpoint_clearance_reaches_stages_4_5_only(rt, tmp_path, monkeypatch):
    """train.final_endpoint_clearance_m moves the final pool's endpoints, the final stage's world and its periodic
    evaluation, exactly as the same arena.endpoint_clearance_m would there; stage 1-3 keys and pools keep 1.5 m."""
    import numpy as np

    import cmrl_ti.train.ppo as ppo_module
    from cmrl_ti.sim.endpoints import surface_gap_m
    from cmrl_ti.train.pipeline import Pipeline, stage_keys

    base = ["scene.pool_size=8", "train.final_rows.fraction=0"]
    knob = load_config(None, [*base, "train.final_endpoint_clearance_m=0.5"])
    whole = load_config(None, [*base, "arena.endpoint_clearance_m=0.5"])
    plain = load_config(None, base)
    pipe = Pipeline(knob, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False)
    assert pipe.cfg.arena.endpoint_clearance_m == 1.5 and pipe.final_cfg.arena.endpoint_clearance_m == 0.5
    assert stage_keys(knob) == stage_keys(plain)
    assert pipe.pool().scenes == Pipeline(plain, "cmrl", tmp_path / "p", device=rt.torch_device).pool().scenes
    final = pipe.final_pool().scenes
    assert final == Pipeline(whole, "cmrl", tmp_path / "w", device=rt.torch_device).final_pool().scenes
    gaps = [surface_gap_m(np.array([s.start_m, s.goal_m]), np.asarray(s.cylinders_m)).min() for s in final]
    assert min(gaps) >= 0.5 and min(gaps) < 1.5  # closer than the arena allows, as far as the knob allows

    monkeypatch.setattr(Pipeline, "_build_eval_plan", lambda self, cfg: ("plan", cfg.arena.endpoint_clearance_m))
    assert pipe.eval_plan() == ("plan", 1.5) and pipe.final_eval_plan() == ("plan", 0.5)
    same = Pipeline(plain, "cmrl", tmp_path / "same", device=rt.torch_device)
    assert same.final_cfg is same.cfg and same.final_eval_plan() is same.eval_plan()

    seen = []

    class Trainer:  # records what each PPO stage would fly, then stops
        def __init__(self, cfg, *args, eval_plan=None, **kwargs):
            seen.append((cfg.arena.endpoint_clearance_m, eval_plan()))
            raise StopIteration

    monkeypatch.setattr(ppo_module, "PPOTrainer", Trainer)
    for final_stage in (False, True):
        with pytest.raises(StopIteration):
            pipe._ppo(knob.train.final, None, tmp_path / "ppo", "x", None, final=final_stage)
    assert seen == [(1.5, ("plan", 1.5)), (0.5, ("plan", 0.5))]
    with pytest.raises(ValueError, match="final_endpoint_clearance_m"):
        load_config(None, ["train.final_endpoint_clearance_m=-0.1"])


def test_final_stall_start_reaches_the_final_stage_only(rt, tmp_path):
    """train.final_stall_start sets scene.stall_start.fraction for stages 4-5; stage keys stay those of the
    run without it, so the shared stages 1-3 are reused."""
    from cmrl_ti.train.pipeline import Pipeline, stage_keys

    base = ["scene.pool_size=8"]
    knob = load_config(None, [*base, "train.final_stall_start=0.25"])
    pipe = Pipeline(knob, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False)
    assert pipe.cfg.scene.stall_start.fraction == 0.0 and pipe.final_cfg.scene.stall_start.fraction == 0.25
    assert stage_keys(knob) == stage_keys(load_config(None, base))
    assert Pipeline(load_config(None, base), "cmrl", tmp_path / "p", device=rt.torch_device).final_cfg.scene \
        .stall_start.fraction == 0.0
    with pytest.raises(ValueError, match="final_stall_start"):
        load_config(None, ["train.final_stall_start=1.5"])


def test_stage_1_below_its_stop_success_warns(rt, tmp_path):
    """Two iterations cannot reach the stop success: the stage says so in the log and in its stage.json."""
    from cmrl_ti.train.pipeline import Pipeline

    cfg = tiny_cfg("train.initial.stop_success=1.0")
    lines = []
    pipe = Pipeline(cfg, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False, log=lines.append)
    pipe._eval_plan = small_eval_plan(cfg)
    info = pipe._stage_initial(False)
    assert info["final_success_mean"] < 1.0 and info["reached_stop_success"] is False
    assert any(line.startswith("warning: stage 1 ended below its stop success 1.00") for line in lines)
    assert json.loads((pipe.shared("initial") / "stage.json").read_text())["reached_stop_success"] is False


def test_stage_2_can_fly_the_final_pool(rt, tmp_path, monkeypatch):
    """train.coverage.pool=final records stage 2 in the final stage's pool (rows included): the dataset and
    everything fitted on it get keys of their own, which follow the final pool's settings; stage 1 is shared."""
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.represent.dataset import read_manifest as read_dataset_manifest
    from cmrl_ti.train.pipeline import Pipeline, stage_keys

    rows = "train.final_rows.fraction=0.3"
    stage, final = tiny_cfg(rows), tiny_cfg(rows, "train.coverage.pool=final")
    a, b = stage_keys(stage), stage_keys(final)
    assert a["initial"] == b["initial"]
    assert {k for k in a if a[k] != b[k]} == {"dataset", "vae-ca", "vae-raw", "lstm-ca", "lstm-raw"}
    assert stage_keys(tiny_cfg("train.final_rows.fraction=0.5", "train.coverage.pool=final"))["dataset"] != b["dataset"]
    assert stage_keys(tiny_cfg("train.final_rows.fraction=0.5"))["dataset"] == a["dataset"]
    clear = "train.final_endpoint_clearance_m=0.75"  # moves the final pool's endpoints, so a final-pool dataset
    assert stage_keys(tiny_cfg(rows, "train.coverage.pool=final", clear))["dataset"] != b["dataset"]
    assert stage_keys(tiny_cfg(rows, clear)) == a
    goal = "train.final_rows.goal_fraction"  # added later: its default leaves every key, a value moves the pool's
    assert stage_keys(tiny_cfg(rows, "train.coverage.pool=final", f"{goal}=0.0")) == b
    assert stage_keys(tiny_cfg(rows, "train.coverage.pool=final", f"{goal}=0.8"))["dataset"] != b["dataset"]

    pipe = Pipeline(final, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False, log=lambda s: None)
    monkeypatch.setattr(pipe, "initial_policy", lambda: ReactiveController(final))
    pools = []
    monkeypatch.setattr(pipe, "final_pool", lambda: pools.append("final") or Pipeline.final_pool(pipe))
    monkeypatch.setattr(pipe, "pool", lambda: pools.append("stage") or Pipeline.pool(pipe))
    info = pipe._collect(False)
    assert pools[0] == "final" and info["episodes"] == final.train.collect_episodes
    assert read_dataset_manifest(pipe.shared("dataset") / "data")["collect"]["pool"] == "final"
    with pytest.raises(ValueError, match="pool"):
        tiny_cfg("train.coverage.pool=test")


def test_scan_head_and_ego_motion_key_the_stages_they_feed(rt, tmp_path, monkeypatch):
    """represent.memory.scan_bins records scans in stage 2 (a dataset of its own, so every fit after it moves);
    ego_motion changes only the LSTMs; at their defaults every key is as before. The fit reads both."""
    from cmrl_ti.baselines.reactive import ReactiveController
    from cmrl_ti.represent.dataset import load_dataset
    from cmrl_ti.train.pipeline import Pipeline, stage_keys

    plain = stage_keys(tiny_cfg())
    assert stage_keys(tiny_cfg("represent.memory.scan_bins=0", "represent.memory.ego_motion=false")) == plain
    scan = stage_keys(tiny_cfg("represent.memory.scan_bins=8"))
    assert {k for k in plain if plain[k] != scan[k]} == {"dataset", "vae-ca", "vae-raw", "lstm-ca", "lstm-raw"}
    ego = stage_keys(tiny_cfg("represent.memory.ego_motion=true"))
    assert {k for k in plain if plain[k] != ego[k]} == {"lstm-ca", "lstm-raw"}

    cfg = tiny_cfg("represent.memory.scan_bins=8", "represent.memory.ego_motion=true",
                   "train.memory_features=latent_past_scan", "train.collect_episodes=3")
    pipe = Pipeline(cfg, "cmrl", tmp_path / "run", device=rt.torch_device, progress=False, log=lambda s: None)
    monkeypatch.setattr(pipe, "initial_policy", lambda: ReactiveController(cfg))
    pipe._collect(False)
    assert load_dataset(pipe.shared("dataset") / "data").scan_m.shape[1] == 8
    pipe._represent(False)
    enc = pipe.encoder()
    assert enc.memory.scan_bins == 8 and enc.memory.ego_motion and enc.memory_features == "latent_past_scan"


def test_refit_round_fine_tunes_every_fit_on_the_source_policys_flights(rt, tmp_path):
    """train.refit.source: a run of the source variant (shared, refit off) flies the refit dataset in the
    final pool; the variant's VAE and LSTM are fine-tuned from the first round's weights on it, the final stage
    trains on that encoder, and the same command again retrains nothing."""
    import numpy as np

    from cmrl_ti.represent.dataset import load_dataset
    from cmrl_ti.represent.encoder import FrozenEncoder
    from cmrl_ti.represent.memory import load_memory
    from cmrl_ti.represent.vae import load_vae
    from cmrl_ti.train.pipeline import Pipeline, run_config_hash, stage_keys

    plain, cfg = tiny_cfg(), tiny_cfg("train.refit.source=carl", "train.refit.episodes=3")
    first = stage_keys(plain)
    keys = stage_keys(cfg)
    assert {k: keys[k] for k in first} == first  # the first round is the one a run without refit makes
    assert set(keys) - set(first) == {"source", "refit-dataset", "vae-ca-refit", "vae-raw-refit", "lstm-ca-refit",
                                      "lstm-raw-refit"}
    assert stage_keys(tiny_cfg("train.refit.episodes=9")) == first  # off: its other settings change nothing
    assert run_config_hash(tiny_cfg("train.refit.lr_scale=0.5")) == run_config_hash(plain)
    assert run_config_hash(cfg) != run_config_hash(plain)
    more = stage_keys(tiny_cfg("train.refit.source=carl", "train.refit.episodes=5"))
    assert more["source"] == keys["source"] and more["refit-dataset"] != keys["refit-dataset"]
    slower = stage_keys(tiny_cfg("train.refit.source=carl", "train.refit.episodes=3", "train.refit.lr_scale=0.1"))
    assert {k for k in keys if keys[k] != slower[k]} == {"vae-ca-refit", "vae-raw-refit", "lstm-ca-refit",
                                                          "lstm-raw-refit"}
    assert stage_keys(tiny_cfg("train.refit.source=cmrl"))["source"].startswith("source-cmrl-")

    pipe = Pipeline(cfg, "cmrl", tmp_path / "runs" / "cmrl", export_dir=tmp_path / "policies" / "cmrl",
                    device=rt.torch_device, progress=False, log=lambda s: None)
    pipe._eval_plan = small_eval_plan(cfg)
    run = pipe.run()
    refit = run["stages"]["refit"]
    assert not refit["skipped"] and refit["dataset"]["episodes"] == 3
    source = pipe.shared("source")
    assert read_manifest(source / "policy")["variant"] == "carl"
    assert json.loads((source / "run.json").read_text())["stages"]["refit"]["off"]  # the source has no round
    data = pipe.shared("refit-dataset") / "data"
    assert load_dataset(data).episodes == 3
    assert json.loads((data / "manifest.json").read_text())["policy"] == str(source / "policy")
    for name, load in (("vae-ca", load_vae), ("lstm-ca", load_memory)):
        before = load(pipe.shared(name) / ("vae.pt" if name.startswith("vae") else "memory.pt"))[0].state_dict()
        after = load(pipe.shared(f"{name}-refit") / ("vae.pt" if name.startswith("vae") else "memory.pt"))[0]
        assert any(not torch.equal(before[k], v) for k, v in after.state_dict().items()), name
    shipped = FrozenEncoder.load(tmp_path / "policies" / "cmrl" / "encoder", camera=cfg.camera)
    refitted = pipe.encoder(refit=True)
    for a, b in ((shipped.vae, refitted.vae), (shipped.memory, refitted.memory)):
        assert all(np.array_equal(x.detach().numpy(), y.detach().numpy())
                   for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert "refit" in read_manifest(tmp_path / "policies" / "cmrl")["stage_wall_s"]
    again = pipe.run()
    assert again["stages"]["refit"]["skipped"] and again["stages"]["final"]["skipped"]


def test_settings_added_later_keep_old_hashes_at_their_default(tmp_path):
    """A new option at its default leaves stage keys and the run-folder hash as they were; set, it changes
    only the stages it feeds (here the LSTMs), and an existing run folder refuses the other configuration."""
    from cmrl_ti.config.io import to_dict
    from cmrl_ti.train.pipeline import ADDED_SETTINGS, Pipeline, _hashed_settings, stage_keys

    plain = load_config(None, ["scene.pool_size=6"])
    explicit = load_config(None, ["scene.pool_size=6", "represent.memory.thin_weight=0.0"])
    weighted = load_config(None, ["scene.pool_size=6", "represent.memory.thin_weight=10"])
    assert "thin_weight" in to_dict(plain)["represent"]["memory"]
    assert all(path[-1] not in _hashed_settings(plain)["represent"]["memory"] for path in ADDED_SETTINGS)
    assert "thin_weight" in _hashed_settings(weighted)["represent"]["memory"]
    assert stage_keys(plain) == stage_keys(explicit)
    a, b = stage_keys(plain), stage_keys(weighted)
    assert {k for k in a if a[k] != b[k]} == {"lstm-ca", "lstm-raw"}
    Pipeline(plain, "cmrl", tmp_path / "run", progress=False)._check_run_folder()
    Pipeline(explicit, "cmrl", tmp_path / "run", progress=False)._check_run_folder()  # same run: resumes
    with pytest.raises(ValueError, match="another configuration"):
        Pipeline(weighted, "cmrl", tmp_path / "run", progress=False)._check_run_folder()
    # A changed default: the earlier behaviour keeps the old hash, the new default gets a new run folder.
    legacy = load_config(None, ["scene.pool_size=6", "train.memory_features=hidden"])
    assert "memory_features" not in _hashed_settings(legacy)["train"]
    assert _hashed_settings(plain)["train"]["memory_features"] == "latent_now"
    assert stage_keys(legacy) == stage_keys(plain)  # an actor-side choice: every shared stage is reused
    unswapped = load_config(None, ["scene.pool_size=6", "train.memory_swap=0.0"])  # the default before E22
    assert "memory_swap" not in _hashed_settings(unswapped)["train"]
    assert _hashed_settings(plain)["train"]["memory_swap"] == 0.3
    assert stage_keys(unswapped) == stage_keys(plain)
    held = load_config(None, ["scene.pool_size=6", "train.memory_hold=0.15"])  # E27's option, off by default
    assert "memory_hold" not in _hashed_settings(plain)["train"]
    assert _hashed_settings(held)["train"]["memory_hold"] == 0.15
    assert stage_keys(held) == stage_keys(plain)
    floored = load_config(None, ["scene.pool_size=6", "reward.distance_floor_m=1.0"])  # E53's reward option
    assert "distance_floor_m" not in _hashed_settings(plain)["reward"]
    assert stage_keys(floored)["initial"] != stage_keys(plain)["initial"]  # stage 1 trains on the reward too
    Pipeline(legacy, "cmrl", tmp_path / "old", progress=False)._check_run_folder()
    with pytest.raises(ValueError, match="another configuration"):
        Pipeline(plain, "cmrl", tmp_path / "old", progress=False)._check_run_folder()
    # The calibrate stage keys itself: a run folder resumes under other calibration settings.
    recalibrated = load_config(None, ["scene.pool_size=6", "train.calibrate.gains=[1.0]"])
    assert stage_keys(recalibrated) == stage_keys(plain)
    Pipeline(recalibrated, "cmrl", tmp_path / "run", progress=False)._check_run_folder()
