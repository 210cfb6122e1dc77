"""A pool of scenes packed into padded torch tensors that the Taichi kernels read directly.

Environments do not own cylinder arrays: each holds an index into the pool (``env_scene``), so a reset is an
index write, and the renderer and the collision check read the pool in place (no copies in the step loop).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    from .scene import Scene


@dataclass(frozen=True)
class SceneBatch:
    """Scenes padded to a common cylinder count. All tensors are contiguous float32 / int32.

    Attributes:
        cylinders_m: ``[x_m, y_m, radius_m]`` per cylinder, padded rows are zero. Shape: (P, K_max, 3).
        counts: Valid cylinders per scene. Shape: (P,).
        start_m: Start positions. Shape: (P, 3).
        goal_m: Goal positions. Shape: (P, 3).
        shortest_path_m: Shortest collision-free path length per scene. Shape: (P,).
        room_min_m: Room lower corner shared by all scenes. Shape: (3,) (Python floats).
        room_max_m: Room upper corner. Shape: (3,).
        min_altitude_m: Flight-region lower bound in z.
        scenes: The source scenes (for metadata and export).
    """

    cylinders_m: torch.Tensor
    counts: torch.Tensor
    start_m: torch.Tensor
    goal_m: torch.Tensor
    shortest_path_m: torch.Tensor
    room_min_m: tuple[float, float, float]
    room_max_m: tuple[float, float, float]
    min_altitude_m: float
    scenes: tuple[Scene, ...]

    @property
    def size(self) -> int:
        """Number of scenes P."""
        return int(self.counts.shape[0])


def pack_scenes(scenes: Sequence[Scene], device: torch.device | str = "cpu") -> SceneBatch:
    """Pack scenes that share one room into a :class:`SceneBatch` on ``device``.

    Raises:
        ValueError: no scenes, or scenes with different rooms (the kernels take one room box).
    """
    if len(scenes) == 0:
        raise ValueError("pack_scenes needs at least one scene")
    room_min, room_max = tuple(scenes[0].room_min_m), tuple(scenes[0].room_max_m)
    for s in scenes:
        if tuple(s.room_min_m) != room_min or tuple(s.room_max_m) != room_max:
            raise ValueError(f"all scenes of a batch must share one room; got {room_min}-{room_max} and "
                             f"{tuple(s.room_min_m)}-{tuple(s.room_max_m)}")
    k_max = max(1, max(len(s.cylinders_m) for s in scenes))
    cyl = np.zeros((len(scenes), k_max, 3), np.float32)
    for i, s in enumerate(scenes):
        if len(s.cylinders_m):
            cyl[i, : len(s.cylinders_m)] = s.cylinders_m
    f32 = dict(dtype=torch.float32, device=device)
    return SceneBatch(
        cylinders_m=torch.as_tensor(cyl, **f32).contiguous(),
        counts=torch.tensor([len(s.cylinders_m) for s in scenes], dtype=torch.int32, device=device),
        start_m=torch.tensor(np.array([s.start_m for s in scenes]), **f32),
        goal_m=torch.tensor(np.array([s.goal_m for s in scenes]), **f32),
        shortest_path_m=torch.tensor([s.shortest_path_m for s in scenes], **f32),
        room_min_m=tuple(float(v) for v in room_min),
        room_max_m=tuple(float(v) for v in room_max),
        min_altitude_m=float(scenes[0].min_altitude_m),
        scenes=tuple(scenes),
    )
