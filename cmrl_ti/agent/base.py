"""The policy interface every controller implements, and the registry that builds one from a name or kind."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import torch

if TYPE_CHECKING:
    from ..config import Config


class PolicyError(ValueError):
    """A policy name or folder cannot be used (missing, tampered, wrong camera, unknown kind)."""


class Policy(Protocol):
    """Batched controller: ``policy(depth_m (N, H, W), state (N, 14)) -> actions (N, 4)`` in [-1, 1]."""

    name: str

    def reset(self, mask: torch.Tensor) -> None:
        """Forget the per-environment memory where ``mask`` (N,) is True (episode start)."""

    def select(self, env_ids: torch.Tensor) -> None:
        """Keep only the per-environment state of ``env_ids`` (the batch shrank to those, in that order)."""

    def __call__(self, depth_m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Depth (N, H, W) metres and state (N, 14) -> actions (N, 4) in [-1, 1]."""


Factory = Callable[["Config", torch.device, dict[str, Any], "Path | None"], Policy]


def _reactive(cfg: Config, device: torch.device, params: dict[str, Any], folder: Path | None = None) -> Policy:
    from ..baselines.reactive import ReactiveController

    return ReactiveController(cfg, **params)


def _actor(cfg: Config, device: torch.device, params: dict[str, Any], folder: Path | None = None) -> Policy:
    from .actor import load_actor_policy

    return load_actor_policy(cfg, device, params, folder)


BUILTIN: dict[str, Factory] = {
    "baseline/reactive": _reactive,
}
"""Policies that need no folder."""

KINDS: dict[str, Factory] = {
    "reactive": _reactive,
    "actor": _actor,
}
"""Folder kinds: ``manifest["kind"]`` -> factory(cfg, device, params, folder). ``actor`` is a trained
encoder + actor (written by ``train/export.py``)."""
