"""``load_policy``: a built-in name or a verified policy folder -> a batched :class:`~.base.Policy`."""

from __future__ import annotations

from pathlib import Path

import torch

from ..config import Config
from .base import BUILTIN, KINDS, Policy, PolicyError
from .manifest import check_camera, check_camera_record, read_manifest


def load_policy(spec: str, cfg: Config, device: torch.device | str = "cpu", *, check_sampling: bool = True
                ) -> Policy:
    """Build the policy named ``spec`` (built-in name or folder) for the camera and limits of ``cfg``.

    ``check_sampling=False`` lets a folder policy fly with another depth sampling than it was trained with
    (see :func:`~.manifest.check_camera`).
    """
    device = torch.device(device)
    if spec in BUILTIN:
        policy = BUILTIN[spec](cfg, device, {}, None)
        policy.name = spec
        return policy
    manifest = read_manifest(spec)
    check_camera_record(spec, manifest)
    check_camera(manifest, cfg.camera, spec, check_sampling=check_sampling)
    kind = manifest["kind"]
    if kind not in KINDS:
        raise PolicyError(f"policy {spec}: kind {kind!r} is not supported by this version "
                          f"(supported: {', '.join(KINDS)})")
    try:
        policy = KINDS[kind](cfg, device, dict(manifest.get("params", {})), Path(spec))
    except (ValueError, OSError, KeyError) as exc:
        raise PolicyError(f"policy {spec} cannot be loaded: {exc}") from None
    policy.name = spec
    return policy
