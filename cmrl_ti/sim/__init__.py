"""Simulator: scenes, the Taichi depth renderer, point-mass dynamics and collisions, the batched world."""
