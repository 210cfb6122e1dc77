"""Join exported policy folders that share one frozen encoder into one policy that flies their mean action.

PPO seeds of the same variant on the same encoder (``cmrl train --encoder DIR --seed S``) differ a lot at the
test scales while their nominal validation cannot tell them apart (``docs/experiments.md``, E34). Averaging their
actors' action means is a seed ensemble: :func:`~cmrl_ti.agent.actor.average_actors` builds it as one plain
actor (block-diagonal layers), so the folder this writes is an ordinary ``actor`` policy folder: evaluation, the
dashboard, ONNX and deployment fly it with no new code. Each member keeps its own calibrated memory gain (it is
already folded into its actor); the manifest records the members.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..agent.actor import Actor, average_actors
from ..agent.manifest import check_camera, read_manifest
from ..config import Config
from ..represent.encoder import FrozenEncoder

ENCODER_FILES = ("encoder/encoder.pt", "encoder/encoder.json")


def check_members(folders: Sequence[str | Path]) -> list[dict[str, Any]]:
    """The members' manifests, after checking they can be averaged: two or more distinct trained (``actor``)
    folders of one variant, with the same encoder files (sha256) and camera. Raises ``ValueError`` otherwise.
    """
    folders = [Path(f) for f in folders]
    if len(folders) < 2:
        raise ValueError(f"an ensemble needs at least two policy folders, got {len(folders)}")
    if len({f.resolve() for f in folders}) != len(folders):
        raise ValueError("a policy folder is named twice; an ensemble averages distinct runs")
    manifests = [read_manifest(f) for f in folders]
    ref, ref_folder = manifests[0], folders[0]
    for folder, m in zip(folders, manifests):
        if m["kind"] != "actor":
            raise ValueError(f"{folder} is a {m['kind']!r} policy; only trained (actor) policies form an ensemble")
        if m.get("variant") != ref.get("variant"):
            raise ValueError(f"{folder} is variant {m.get('variant')!r}, {ref_folder} is {ref.get('variant')!r}")
        if m["camera"] != ref["camera"]:
            raise ValueError(f"{folder} was trained with camera {m['camera']}, {ref_folder} with {ref['camera']}")
        for name in ENCODER_FILES:
            if m["files"].get(name) != ref["files"].get(name):
                raise ValueError(f"{folder} and {ref_folder} have different encoders ({name}); train the members "
                                 f"on one encoder with `cmrl train --encoder {ref_folder}/encoder --seed S`")
    return manifests


def ensemble_policy(folders: Sequence[str | Path], out_dir: str | Path, cfg: Config) -> dict[str, Any]:
    """Average the actors of ``folders`` (see :func:`check_members`) and export the result to ``out_dir``.

    ``cfg`` is the configuration recorded in the new folder (normally the first member's ``config.yaml``);
    its seed picks the ONNX check's flights. The training curve is the first member's. The manifest's
    ``stage_wall_s`` adds up the members' (the ensemble's compute), ``training`` lists each member's folder,
    seed, training summary and calibration. Returns the export's ONNX check with the members.
    """
    from .export import export_policy

    folders = [Path(f) for f in folders]
    manifests = check_members(folders)
    check_camera(manifests[0], cfg.camera, str(folders[0]))
    encoder = FrozenEncoder.load(folders[0] / "encoder", camera=cfg.camera)
    actors = [Actor.load(f / "actor.pt", f / "actor.json") for f in folders]
    actor = average_actors(actors)
    members = [{"folder": str(f), "seed": m.get("seed"), "training": m.get("training", {}),
                "calibration": m.get("calibration", {})} for f, m in zip(folders, manifests)]
    wall: dict[str, float] = {}
    for m in manifests:
        for stage, s in m.get("stage_wall_s", {}).items():
            wall[stage] = wall.get(stage, 0.0) + float(s)
    # every gain folded into the new actor (a member that is itself an ensemble brings its members' gains)
    gains = [g for m in manifests for g in (m.get("calibration", {}).get("member_gains")
                                             or [m.get("calibration", {}).get("gain", 1.0)])]
    report = export_policy(out_dir, encoder, actor, cfg, variant=str(manifests[0].get("variant")),
                           curve=folders[0] / "curve.csv", stage_wall_s=wall, summary={"ensemble": members},
                           calibration={"reason": "ensemble of calibrated members", "member_gains": gains})
    return {**report, "members": [str(f) for f in folders], "member_gains": gains}
