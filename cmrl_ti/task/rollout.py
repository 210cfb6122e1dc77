"""One rollout step and one outcome vocabulary, for every loop that flies a policy.

Evaluation (:func:`cmrl_ti.evaluate.flights.fly`), dataset collection (:func:`cmrl_ti.represent.dataset.collect`),
the dashboard (:class:`cmrl_ti.dashboard.live.LiveSim`) and the export's recorded inputs all advance a
:class:`~cmrl_ti.sim.world.World` with :func:`step`: render, observe, act (rows outside ``active`` get zero
actions), step the dynamics. Training's :class:`~cmrl_ti.task.vec_env.CmrlVecEnv` gets its actions from rsl-rl
instead, and shares :func:`classify` for its episode log.

Outcomes: ``arrive`` (goal reached without collision: a success), ``collision``, ``exceed`` (left the flight
region), ``timeout`` (the time limit), ``diverged`` (the integrator produced a non-finite or absurd state).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from ..sim import dynamics
from . import navigation

OUTCOMES: tuple[str, ...] = ("arrive", "collision", "exceed", "timeout", "diverged")
"""Every way a flight ends; index = outcome code."""
ARRIVE, COLLISION, EXCEED, TIMEOUT, DIVERGED = range(len(OUTCOMES))
FLYING = -1
"""Code of a flight that has not ended."""

_EVENT_TO_OUTCOME = {dynamics.EVENT_NONE: FLYING, dynamics.EVENT_COLLISION: COLLISION,
                     dynamics.EVENT_EXCEED: EXCEED, dynamics.EVENT_ARRIVE: ARRIVE, dynamics.EVENT_DIVERGED: DIVERGED}


_LUTS: dict[torch.device, torch.Tensor] = {}


def _lut(device: torch.device) -> torch.Tensor:
    """Event code -> outcome code, built once per device (``classify`` runs every step)."""
    if device not in _LUTS:
        lut = torch.full((max(_EVENT_TO_OUTCOME) + 1,), FLYING, dtype=torch.long)
        for ev, code in _EVENT_TO_OUTCOME.items():
            lut[ev] = code
        _LUTS[device] = lut.to(device)
    return _LUTS[device]


def classify(event: torch.Tensor, timed_out: torch.Tensor | None = None) -> torch.Tensor:
    """Outcome codes of a step: ``event`` (N,) from ``World.step``, ``timed_out`` (N,) bool where the time limit
    is reached. A terminal event wins over the time limit. Returns (N,) long, :data:`FLYING` where flights go on.
    """
    code = _lut(event.device)[event.long()]
    if timed_out is not None:
        code = torch.where((code == FLYING) & timed_out.to(code.device), TIMEOUT, code)
    return code


def outcome_names(codes: torch.Tensor) -> list[str]:
    """Outcome codes (N,) of ended flights -> their names."""
    return [OUTCOMES[c] for c in codes.tolist()]


@dataclass
class Step:
    """What one control step saw and did. Shapes: (N, H, W) metres, (N, 14), (N, 4) in [-1, 1], (N,)."""

    depth_m: torch.Tensor
    """The rendered depth the policy saw (the renderer's buffer: clone it to keep it past the next render)."""
    state: torch.Tensor
    """``s_t``."""
    actions: torch.Tensor
    """The actions applied (zero outside ``active``, after ``perturb``)."""
    event: torch.Tensor
    """``World.step``'s event codes (``dynamics.EVENT_*``)."""


def step(world, policy: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], active: torch.Tensor | None = None,
         perturb: Callable[[torch.Tensor], torch.Tensor] | None = None) -> Step:
    """Render, observe, act and step ``world`` once.

    Args:
        world: The batched :class:`~cmrl_ti.sim.world.World`.
        policy: ``policy(depth_m (N, H, W), state (N, 14)) -> actions (N, 4)``.
        active: (N,) bool; other rows get zero actions (finished flights hover until the batch moves on).
        perturb: Applied to the (masked) actions before the step, e.g. exploration noise.
    """
    depth = world.render()
    state = navigation.observation(world, world.cfg.reward)
    actions = policy(depth, state)
    if active is not None:
        actions = torch.where(active[:, None], actions, torch.zeros_like(state[:, :4]))
    if perturb is not None:
        actions = perturb(actions)
    return Step(depth_m=depth, state=state, actions=actions, event=world.step(actions))
