"""What every configuration section shares: the error type, the one validation helper and the size bounds."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Self


class ConfigError(ValueError):
    """A configuration key is unknown or its value is invalid; the message names the dotted key."""


MAX_IMAGE_SIDE_PX = 2048
"""Largest accepted depth image side (the paper's camera is 256 x 256)."""
MAX_ENVS = 65536
"""Largest accepted number of parallel environments."""
MAX_BATCH_PIXELS = 1 << 28
"""Largest accepted environments x image pixels (1 GiB of float32 depth per step)."""


def check(ok: bool, key: str, message: str) -> None:
    """Raise :class:`ConfigError` ``"key: message"`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}: {message}")


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """The fitting fields the VAE and the LSTM share (one fitting loop runs both)."""

    learning_rate: float = 1e-3
    """Adam learning rate."""
    batch_size: int = 64
    """Samples (images or sequences) per batch."""
    max_epochs: int = 40
    """Upper bound on epochs; training normally ends by early stopping on the held-out loss (``patience``) or
    at ``time_budget_s``."""
    time_budget_s: float = 720.0
    """Wall-clock budget: no new epoch starts after this. The metrics record which of patience, budget or
    ``max_epochs`` ended the fit."""
    patience: int = 3
    """Epochs without held-out improvement before stopping."""

    def __post_init__(self) -> None:
        check(self.learning_rate > 0, "learning_rate", "must be positive")
        check(1 <= self.batch_size <= MAX_ENVS, "batch_size", f"must be in [1, {MAX_ENVS}], got {self.batch_size}")
        check(self.max_epochs >= 1, "max_epochs", "must be >= 1")
        check(self.time_budget_s > 0, "time_budget_s", "must be positive")
        check(self.patience >= 1, "patience", "must be >= 1")

    def finetuning(self, lr_scale: float, max_epochs: int | None = None) -> Self:
        """These settings for fine-tuning existing weights: ``lr_scale`` times the learning rate (and
        ``max_epochs`` in place of the cap, when given).
        """
        return dataclasses.replace(self, learning_rate=self.learning_rate * lr_scale,
                                   max_epochs=max_epochs or self.max_epochs)
