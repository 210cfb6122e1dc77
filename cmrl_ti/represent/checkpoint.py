"""Checkpoint files of the representation stage: content hashes and verified reading.

``vae.pt`` and ``memory.pt`` are dicts ``{"format", "state_dict", "meta", "config", "metrics",
"content_sha256"}``; the encoder folder hashes its weights the same way. Reading checks the format and, when
present, the content hash, so an edited or corrupted file is refused instead of silently used.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch


def content_hash(weights: dict[str, Any], config: dict[str, Any]) -> str:
    """sha256 over every tensor, then the config as sorted-key JSON (without the hash itself).

    ``weights`` holds nested state dicts under ``"vae"`` / ``"memory"`` (an encoder) and/or tensors at the top
    level (a flat state dict, such as the actor's). Each tensor contributes its dotted key name, then
    ``tensor.numpy().tobytes()`` (C order whatever the memory format), in the state dicts' key order. A key that
    is neither a tensor nor a known part is an error, so no weight can be left out of the hash.
    """
    h = hashlib.sha256()
    for part in ("vae", "memory"):
        for key, t in (weights.get(part) or {}).items():
            h.update(f"{part}.{key}".encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    for key, t in weights.items():
        if key in ("vae", "memory"):
            continue
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"content_hash: {key!r} is neither a tensor nor a 'vae' / 'memory' state dict")
        h.update(key.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    cfg = {k: v for k, v in config.items() if k != "content_sha256"}
    h.update(json.dumps(cfg, sort_keys=True).encode())
    return h.hexdigest()


def checkpoint_hash(ckpt: dict[str, Any], part: str) -> str:
    """Content hash of a ``vae.pt`` (``part="vae"``) / ``memory.pt`` (``"memory"``): weights, meta and config."""
    return content_hash({part: ckpt["state_dict"]}, {"meta": ckpt["meta"], "config": ckpt["config"]})


def with_hash(ckpt: dict[str, Any], part: str) -> dict[str, Any]:
    """The checkpoint dict with its ``content_sha256`` added."""
    return {**ckpt, "content_sha256": checkpoint_hash(ckpt, part)}


def read_checkpoint(path: str | Path, fmt: str, part: str, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Load a checkpoint dict, checking its format and (when present) its content hash.

    Raises:
        ValueError: another format, or a hash mismatch (weights or metadata modified).
    """
    ckpt = torch.load(Path(path), map_location=device, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise ValueError(f"{path} is not a {part} checkpoint (format {fmt!r})")
    if "content_sha256" in ckpt and checkpoint_hash(ckpt, part) != ckpt["content_sha256"]:
        raise ValueError(f"{path}: content hash mismatch (weights or metadata modified); retrain or restore it")
    return ckpt
