"""Shared fixtures: the Taichi CPU runtime (initialised once per session) and hand-built scenes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cmrl_ti import runtime
from cmrl_ti.config import ArenaConfig


@pytest.fixture(scope="session")
def rt():
    """The CPU runtime (Taichi x64 backend)."""
    return runtime.init("cpu")


def make_scene(cylinders, start=(0.0, 1.0, 3.0), goal=(0.0, 29.0, 3.0), **kw):
    """A Scene with the given ``[x, y, r]`` rows in the default garage (no generation, no path search)."""
    from cmrl_ti.sim.scene import Scene

    arena = ArenaConfig()
    return Scene(cylinders_m=np.asarray(cylinders, np.float64).reshape(-1, 3), room_min_m=arena.room_min_m,
                 room_max_m=arena.room_max_m, start_m=tuple(start), goal_m=tuple(goal), preset=kw.get("preset", "custom"),
                 radius_m=kw.get("radius_m", 1.0), seed=kw.get("seed", 0), shortest_path_m=kw.get("path", 28.0),
                 body_radius_m=0.15, min_altitude_m=arena.min_altitude_m)


def f32(*rows):
    """A contiguous float32 tensor from nested rows."""
    return torch.tensor(rows, dtype=torch.float32).contiguous()


@pytest.fixture(autouse=True)
def _private_cache(tmp_path_factory, monkeypatch):
    """Keep plan caches (``$XDG_CACHE_HOME/cmrl_ti``) out of the user's home during tests."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path_factory.getbasetemp() / "xdg-cache"))
