"""A policy folder's ``manifest.json``: what it holds, and the checks made before a folder is flown.

A policy is named either by a built-in name (``baseline/reactive``) or by a folder (``policies/cmrl``) holding
``manifest.json``::

    {"format": "cmrl-policy/1", "name": "cmrl", "kind": "...", "camera": {profile, width_px, height_px,
     hfov_deg, max_range_m}, "files": {"relative/path": "<sha256>"}, "params": {...}, ...}

Reading verifies every listed file's sha256; the camera checks refuse a folder whose camera does not match the
run's camera (a policy sees the world through the resolution, FOV and range it was trained with) or disagrees
with what its own hashed files record.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..config import CameraConfig
from ..fileio import atomic_write_text, sha256_file
from .base import BUILTIN, PolicyError

POLICY_FORMAT = "cmrl-policy/1"
MANIFEST = "manifest.json"
CAMERA_KEYS = ("width_px", "height_px", "hfov_deg", "max_range_m")


def camera_signature(camera: CameraConfig) -> dict[str, Any]:
    """What a policy's input depends on: profile name, resolution, FOV and range."""
    return {"profile": camera.profile, "sampling": camera.sampling, **{k: getattr(camera, k) for k in CAMERA_KEYS}}


def write_manifest(folder: str | Path, *, name: str, kind: str, camera: CameraConfig,
                   params: dict[str, Any] | None = None, files: list[str] = (), **extra: Any) -> Path:
    """Write ``manifest.json`` for a policy folder, hashing the listed files (paths relative to ``folder``)."""
    folder = Path(folder)
    manifest = {"format": POLICY_FORMAT, "name": name, "kind": kind, "camera": camera_signature(camera),
                "params": params or {}, "files": {f: sha256_file(folder / f) for f in files}, **extra}
    path = folder / MANIFEST
    atomic_write_text(path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return path


def read_manifest(folder: str | Path) -> dict[str, Any]:
    """Read and verify a policy folder's manifest (format and sha256 of every listed file)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PolicyError(f"policy folder {folder} does not exist (built-in policies: {', '.join(BUILTIN)})")
    path = folder / MANIFEST
    if not path.is_file():
        raise PolicyError(f"{folder} is not a policy folder: it has no {MANIFEST}")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise PolicyError(f"{path}: not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != POLICY_FORMAT:
        raise PolicyError(f"{path}: \"format\" must be {POLICY_FORMAT!r}")
    for key in ("name", "kind", "camera", "files"):
        if key not in manifest:
            raise PolicyError(f"{path}: missing key {key!r}")
    for rel, digest in manifest["files"].items():
        f = folder / rel
        if not f.is_file():
            raise PolicyError(f"{folder}: file {rel} listed in {MANIFEST} is missing")
        if sha256_file(f) != digest:
            raise PolicyError(f"{folder}: file {rel} fails its sha256 check (modified or corrupted); "
                              f"re-export the policy")
    return manifest


def check_camera_record(folder: str | Path, manifest: dict[str, Any]) -> None:
    """Refuse a manifest whose camera disagrees with what the folder's hashed files record: the training
    configuration (``config.yaml``: profile, sampling, resolution, FOV, range) and the encoder the weights were
    saved with (``encoder/encoder.json``: resolution and range). Editing the manifest's label alone fails here.
    """
    import yaml

    folder = Path(folder)
    claimed = manifest["camera"]
    records = []
    if (folder / "config.yaml").is_file():
        camera = (yaml.safe_load((folder / "config.yaml").read_text()) or {}).get("camera") or {}
        records.append(("config.yaml", {k: camera.get(k) for k in ("profile", "sampling", *CAMERA_KEYS)}))
    if (folder / "encoder" / "encoder.json").is_file():
        enc = json.loads((folder / "encoder" / "encoder.json").read_text())
        records.append(("encoder/encoder.json", {k: enc.get(k) for k in ("width_px", "height_px", "max_range_m")}))
    for name, record in records:
        bad = [k for k, v in record.items() if v is not None and (claimed.get(k) != v if isinstance(v, str)
                                                                  else float(claimed.get(k, "nan")) != float(v))]
        if bad:
            claims = ", ".join(f"{k}={claimed.get(k)!r}" for k in bad)
            raise PolicyError(f"policy {folder}: {MANIFEST} claims camera {claims} "
                              f"but {name}, which the weights were trained with, says "
                              f"{', '.join(f'{k}={record[k]!r}' for k in bad)}; re-export the policy")


def check_camera(manifest: dict[str, Any], camera: CameraConfig, where: str, *, check_sampling: bool = True) -> None:
    """Refuse a policy trained for another camera, saying which profile it needs.

    ``check_sampling=False`` accepts a different depth sampling (``point`` / ``footprint``): the image keeps its
    size, field of view and range, so the policy runs, on a sensor it was not trained with (a stress test).
    """
    want = manifest["camera"]
    have = camera_signature(camera)
    bad = [k for k in CAMERA_KEYS if k not in want or float(want[k]) != float(have[k])]
    if check_sampling and "sampling" in want and want["sampling"] != camera.sampling:
        bad.append("sampling")
    if bad:
        raise PolicyError(
            f"policy {where} was trained for camera profile {want.get('profile')!r} "
            f"({want.get('width_px')}x{want.get('height_px')}, {want.get('hfov_deg')} deg, "
            f"{want.get('max_range_m')} m, {want.get('sampling', 'unrecorded')} sampling); this run uses "
            f"{have['profile']!r} ({have['width_px']}x{have['height_px']}, {have['hfov_deg']} deg, "
            f"{have['max_range_m']} m, {have['sampling']} sampling): pass "
            + (f"--set camera.sampling={want['sampling']} (cmrl eval --sampling {have['sampling']} flies it anyway, "
               "as a sensor stress test)" if bad == ["sampling"] else f"--profile {want.get('profile')}"))
