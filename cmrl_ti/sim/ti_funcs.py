"""Small Taichi functions the render and dynamics kernels share."""

from __future__ import annotations

import math

import taichi as ti


@ti.func
def wrap_angle(a):
    """An angle (rad) wrapped to [-pi, pi)."""
    return a - 2.0 * math.pi * ti.floor((a + math.pi) / (2.0 * math.pi))
