"""Every class of bad input gets exit status 2 and one ``cmrl: error: ...`` line, before any work, leaving nothing
behind. Runs ``cmrl_ti.cli.main.main`` in process (fast); each case names the class it stands for."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from cmrl_ti.cli.main import main
from cmrl_ti.sim.scene import generate_scene

ROOT = Path(__file__).resolve().parents[1]


def _tree(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_size if p.is_file() else -1 for p in sorted(root.rglob("*"))}


@pytest.fixture
def work(tmp_path, monkeypatch):
    """A folder with a plain file ``f``, a folder ``d``, a valid scene, a fake dataset and broken inputs."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))  # the default plan cache must not be touched
    (tmp_path / "f").write_text("a file\n")
    (tmp_path / "d").mkdir()
    (tmp_path / "d.npy").mkdir()
    generate_scene("nominal", 3.5, 0).save(tmp_path / "scene.json")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "manifest.json").write_text("{}")
    (tmp_path / "broken.yaml").write_text("camera: [unclosed\n")
    (tmp_path / "latin1.yaml").write_bytes("camera: {profile: caf\xe9}\n".encode("latin-1"))
    (tmp_path / "broken.json5").write_text("{{{ not json5")
    (tmp_path / "text.npy").write_text("not an array\n")
    d = json.loads((tmp_path / "scene.json").read_text())
    bad_scenes = {
        "inside": {"cylinders": [[*d["start_m"][:2], 0.5]]},
        "huge-cylinder": {"cylinders": [[0.0, 15.0, 1e308]]},
        "short-path": {"shortest_path_m": 1.0},
        "outside-room": {"cylinders": [[50.0, 15.0, 0.2]]},
        "huge-room": {"room": {"min_m": [-1e300, -2, 0], "max_m": [1e300, 38, 6]}},
        "low-start": {"start_m": [d["start_m"][0], d["start_m"][1], 0.01]},
        "high-floor": {"min_altitude_m": 10},
        "start-is-goal": {"goal_m": d["start_m"]},
    }
    for name, change in bad_scenes.items():
        (tmp_path / f"bad-{name}.json").write_text(json.dumps({**d, **change}))
    return tmp_path


CASES = {
    # paths that are folders, files, below files, or cannot be created
    "scene show --scene DIR": ["scene", "show", "--scene", "d"],
    "deploy hil --scene DIR": ["deploy", "hil", "--scene", "d"],
    "scene generate --out DIR": ["scene", "generate", "--out", "d"],
    "scene generate --out FILE/s.json": ["scene", "generate", "--out", "f/s.json"],
    "scene generate --png FILE/p.png": ["scene", "generate", "--out", "new/s.json", "--png", "f/p.png"],
    "render --out FILE/d.npy": ["render", "--scene", "scene.json", "--pose=0,1,3,0,0,1.57", "--out", "f/d.npy"],
    "render --out DIR.npy": ["render", "--scene", "scene.json", "--pose=0,1,3,0,0,1.57", "--out", "d.npy"],
    "eval --out FILE": ["eval", "--policy", "baseline/reactive", "--out", "f"],
    "eval --out FILE/sub": ["eval", "--policy", "baseline/reactive", "--out", "f/sub"],
    "eval --out /proc/x": ["eval", "--policy", "baseline/reactive", "--out", "/proc/cmrl-test/x"],
    "eval --plan-cache FILE": ["eval", "--policy", "baseline/reactive", "--plan-cache", "f", "--out", "new"],
    "eval --plan-only --plan-cache FILE": ["eval", "--plan-only", "--plan-cache", "f"],
    "eval --plan-only --plan-cache off": ["eval", "--plan-only", "--plan-cache", "off"],
    "eval --plan-only --scene": ["eval", "--plan-only", "--scene", "scene.json", "--plan-cache", "new"],
    "eval --plan-only single-obstacle": ["eval", "--plan-only", "--protocol", "single-obstacle", "--plan-cache", "new"],
    "train --out FILE": ["train", "--variant", "cmrl", "--out", "f"],
    "deploy record --out FILE": ["deploy", "record", "--out", "f"],
    "dataset collect --out DATASET": ["dataset", "collect", "--policy", "baseline/reactive", "--out", "data"],
    "deploy record --out DATASET": ["deploy", "record", "--out", "data"],
    "train ensemble of one folder": ["train", "ensemble", "--policy", str(ROOT / "policies" / "cmrl"), "--out", "new"],
    "train ensemble of one folder twice": ["train", "ensemble", "--policy", str(ROOT / "policies" / "cmrl"),
                                           str(ROOT / "policies" / "cmrl"), "--out", "new"],
    "train ensemble of two variants": ["train", "ensemble", "--policy", str(ROOT / "policies" / "cmrl"),
                                      str(ROOT / "policies" / "merl"), "--out", "new"],
    # configuration files and values
    "--config broken YAML": ["scene", "generate", "--config", "broken.yaml", "--out", "new/s.json"],
    "--config DIR": ["scene", "generate", "--config", "d", "--out", "new/s.json"],
    "--config not UTF-8": ["scene", "generate", "--config", "latin1.yaml", "--out", "new/s.json"],
    "--set broken YAML": ["scene", "generate", "--set", "camera=[unclosed", "--out", "new/s.json"],
    "--threads -3": ["scene", "generate", "--threads", "-3", "--out", "new/s.json"],
    "--threads 0": ["scene", "generate", "--threads", "0", "--out", "new/s.json"],
    "huge image": ["scene", "generate", "--set", "camera.width_px=100000", "--set", "camera.height_px=100000",
                   "--out", "new/s.json"],
    "huge batch": ["eval", "--policy", "baseline/reactive", "--set", "num_envs=65536", "--set",
                   "camera.width_px=2048", "--set", "camera.height_px=2048", "--out", "new"],
    # network endpoints and ports
    "dashboard --port 70000": ["dashboard", "--port", "70000"],
    "dashboard --port -5": ["dashboard", "--port=-5"],
    "dashboard --host nosuch.invalid": ["dashboard", "--host", "nosuch.invalid", "--port", "8765"],
    "deploy hil --wait 0": ["deploy", "hil", "--scene", "scene.json", "--wait", "0"],
    "shaper --connect bogus": ["deploy", "shaper", "--connect", "bogus"],
    "shaper --listen port abc": ["deploy", "shaper", "--listen", "tcp/127.0.0.1:abc"],
    "shaper --connect port abc": ["deploy", "shaper", "--connect", "tcp/127.0.0.1:abc"],
    "shaper --connect unknown host": ["deploy", "shaper", "--connect", "tcp/nosuch.invalid:7447"],
    "shaper --zenoh-config missing": ["deploy", "shaper", "--zenoh-config", "missing.json5"],
    "shaper --zenoh-config broken": ["deploy", "shaper", "--zenoh-config", "broken.json5"],
    "dashboard --attach --connect port abc": ["dashboard", "--attach", "uav0", "--port", "8766",
                                              "--connect", "tcp/127.0.0.1:abc"],
    # input files of the wrong kind
    "ca --in text file": ["ca", "--in", "text.npy", "--out", "new/ca.npy"],
    # scene files that are valid JSON but not a valid scene
    **{f"eval --scene {name}": ["eval", "--policy", "baseline/reactive", "--scene", f"bad-{name}.json", "--out", "new"]
       for name in ("inside", "huge-cylinder", "short-path", "outside-room", "huge-room", "low-start", "high-floor",
                    "start-is-goal")},
}


@pytest.mark.parametrize("argv", CASES.values(), ids=CASES.keys())
def test_bad_input_is_one_line_and_leaves_nothing(work, capsys, argv):
    before = _tree(work)
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("cmrl: error: "), err
    assert "Traceback" not in err
    assert _tree(work) == before  # no partial output, no folder left behind


def test_hil_without_the_other_nodes_times_out_cleanly(work, capsys):
    """The vehicle node waits ``--wait`` seconds for the policy and shaper, then says how to start them."""
    status = main(["deploy", "hil", "--scene", "scene.json", "--wait", "1", "--out", "new"])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("cmrl: error: hil: nodes ['policy', 'shaper'] did not come up in 1 s") and "--wait" in last
    assert not (work / "new").exists()


def test_scene_errors_name_the_field(work, capsys):
    expected = {"inside": '"start_m"', "huge-cylinder": '"cylinders"[0]', "short-path": '"shortest_path_m"',
                "outside-room": '"cylinders"[0]', "huge-room": '"room"', "low-start": '"start_m"',
                "high-floor": '"min_altitude_m"', "start-is-goal": '"goal_m"'}
    for name, field in expected.items():
        assert main(["scene", "show", "--scene", f"bad-{name}.json"]) == 2
        assert f"bad-{name}.json: {field}:" in capsys.readouterr().err


def test_a_real_bug_keeps_its_traceback(monkeypatch):
    import cmrl_ti.cli.cmd_scene as cmd

    def broken(args):
        raise KeyError("internal")

    monkeypatch.setattr(cmd, "run_show", broken)
    with pytest.raises(KeyError):
        main(["scene", "show", "--scene", "x.json"])


def test_render_prints_the_file_it_wrote(work, capsys):
    assert main(["render", "--scene", "scene.json", "--pose=0,1,3,0,0,1.57", "--out", "depth"]) == 0
    assert (work / "depth.npy").is_file()
    assert "-> depth.npy" in capsys.readouterr().out


def test_dataset_inspect_takes_threads():
    from cmrl_ti.cli.main import build_parser

    args = build_parser().parse_args(["dataset", "inspect", "data", "--threads", "1"])
    assert args.threads == 1


def test_files_honour_the_umask(tmp_path):
    """Atomic writes create files as a plain open() would: 0666 less the umask."""
    from cmrl_ti.fileio import atomic_write_text

    old = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "out.json", "{}\n")
        plain = tmp_path / "plain.json"
        plain.write_text("{}\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o644


def test_scene_file_mode_follows_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        generate_scene("nominal", 3.5, 0).save(tmp_path / "s.json")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "s.json").stat().st_mode) == 0o640


@pytest.mark.slow
def test_bench_stdout_is_json_alone():
    """Taichi's banner goes to stderr: `cmrl bench ... | jq` works."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-m", "cmrl_ti.cli.main", "bench", "sim", "--envs", "8", "--steps", "2",
                          "--reference-steps", "1", "--pool", "2", "--threads", "1"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    payload = json.loads(out.stdout)
    assert payload["benchmark"] == "sim"
    assert "[Taichi]" in out.stderr


class _Payload:
    """Unpickling this would run code: ``weights_only`` loading must refuse it."""

    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_checkpoints_load_with_weights_only(tmp_path):
    import numpy as np
    import torch

    from cmrl_ti.fileio import load_checkpoint
    from cmrl_ti.train.ppo import _rng_state, _set_rng_state

    np.random.seed(3)
    state = _rng_state()
    torch.save({"rng": state, "weights": torch.ones(2)}, tmp_path / "ok.pt")
    expected = np.random.rand()
    loaded = load_checkpoint(tmp_path / "ok.pt")
    _set_rng_state(loaded["rng"])
    assert np.random.rand() == expected  # the RNG state survives the plain-data layout
    torch.save({"rng": {"numpy": np.random.get_state()}}, tmp_path / "old.pt")  # the previous layout still loads
    assert load_checkpoint(tmp_path / "old.pt")["rng"]["numpy"][0] == "MT19937"
    torch.save({"evil": _Payload()}, tmp_path / "evil.pt")
    with pytest.raises(Exception, match="Unsupported global|weights_only"):
        load_checkpoint(tmp_path / "evil.pt")


def test_edited_manifest_camera_is_refused(tmp_path):
    import shutil

    from cmrl_ti.agent.base import PolicyError
    from cmrl_ti.agent.loading import load_policy
    from cmrl_ti.agent.manifest import MANIFEST
    from cmrl_ti.config import Config

    folder = tmp_path / "cmrl"
    shutil.copytree(ROOT / "policies" / "cmrl", folder)
    manifest = json.loads((folder / MANIFEST).read_text())
    manifest["camera"]["profile"] = "paper"  # the label only: the resolution still matches the run's camera
    (folder / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(PolicyError, match="claims camera profile='paper' but config.yaml"):
        load_policy(str(folder), Config())


def test_priority_refusal_is_one_clear_error(monkeypatch):
    from cmrl_ti.deploy.sched import apply_priority

    def denied(*args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "setpriority", denied)
    monkeypatch.setattr(os, "sched_setscheduler", denied)
    with pytest.raises(ValueError, match="--nice -5: not permitted"):
        apply_priority(nice=-5)
    with pytest.raises(ValueError, match="--realtime 10: not permitted"):
        apply_priority(realtime=10)
    with pytest.raises(ValueError, match=r"--realtime must be a SCHED_FIFO priority in \[1, 99\]"):
        apply_priority(realtime=0)
    assert apply_priority() == "normal priority"


@pytest.mark.parametrize("endpoint, ok", [
    ("tcp/127.0.0.1:7447", True), ("udp/localhost:7447", True), ("tcp/[::1]:7447", True),
    ("unixsock-stream/tmp/z.sock", True), ("bogus", False), ("tcp/127.0.0.1:abc", False),
    ("tcp/127.0.0.1:70000", False), ("tcp/:7447", False), ("carrier-pigeon/x:1", False),
])
def test_endpoints_are_checked_before_zenoh(endpoint, ok):
    from cmrl_ti.deploy.transport import check_endpoint

    if ok:
        assert check_endpoint(endpoint) == endpoint
    else:
        with pytest.raises(ValueError, match="--connect"):
            check_endpoint(endpoint)
