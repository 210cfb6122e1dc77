"""The calibrate stage: how loudly the memory variants' actor hears its LSTM, chosen at nominal size.

A memory variant's actor reads ``[s_t, mu_t, z~]`` (``latent_*`` readouts; ``[s_t, h_t]`` with ``hidden``),
where ``z~`` (``h_t``) comes from the LSTM (:attr:`~cmrl_ti.represent.encoder.FrozenEncoder.memory_columns`).
Among thin poles that memory knows less than the current frame, and the actor trained with swapped memories
still trusts it too much (``docs/experiments.md``, E27b). Scaling the memory input around the actor's normaliser mean,
``z~ -> m + g (z~ - m)``, turns it down without retraining.

The normalised input ``(z~ - m) / (s + eps)`` then scales by ``g``, so the gain folds exactly into the first
layer's weights on those columns (:func:`scale_memory_input`): the exported actor, its ONNX graph and every
consumer fly the calibrated policy through the one code path, with no gain to remember at run time.

:func:`calibrate` flies the ``validation`` protocol (nominal diameters, several densities; never a test preset)
at each gain of :class:`~cmrl_ti.config.CalibrateConfig` and :func:`choose_gain` keeps the largest gain whose
failure count is within noise of the fewest.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch

from ..agent.actor import Actor, ActorPolicy
from ..config import CalibrateConfig, Config
from ..represent.encoder import FrozenEncoder
from ..task.navigation import OBS_DIM


def memory_inputs(encoder: FrozenEncoder) -> slice | None:
    """The actor's input columns fed by the LSTM (after the 14 state inputs); None without a memory."""
    cols = encoder.memory_columns
    return None if cols is None else slice(OBS_DIM + cols.start, OBS_DIM + cols.stop)


def flights_per_gain(settings: CalibrateConfig) -> int:
    """Validation flights flown at each gain: repetitions x flights x the ``validation`` protocol's radii."""
    from ..evaluate.protocol import VALIDATION_RADII_M

    return settings.repetitions * settings.flights * len(VALIDATION_RADII_M)


def scale_memory_input(actor: Actor, columns: slice, gain: float) -> Actor:
    """A copy of ``actor`` that hears the inputs ``columns`` at ``gain`` around its normaliser's mean.

    Equal to ``actor(x')`` with ``x'[:, columns] = m + gain (x[:, columns] - m)``: the first linear layer's
    weights on those columns are multiplied by ``gain``.
    """
    if gain < 0 or not math.isfinite(gain):
        raise ValueError(f"gain must be finite and >= 0, got {gain}")
    out = copy.deepcopy(actor)
    first = next(m for m in out.mlp if isinstance(m, torch.nn.Linear))
    with torch.no_grad():
        first.weight[:, columns] *= gain
    return out


def choose_gain(failures: Mapping[float, int], z: float) -> float:
    """The largest gain whose failures ``f`` satisfy ``f - f_min <= z sqrt(f + f_min)`` (Poisson counts).

    Args:
        failures: gain -> failed flights, every gain on the same flights.
        z: Standard deviations allowed (0: the gain with the fewest failures, the largest among ties).
    """
    if not failures:
        raise ValueError("choose_gain needs at least one gain")
    fewest = min(failures.values())
    ok = [g for g, f in failures.items() if f - fewest <= z * math.sqrt(f + fewest)]
    return max(ok)


def calibration_key(actor: Actor, settings: CalibrateConfig, seed: int, *, flights_only: bool = False) -> str:
    """What a calibration depends on: the actor's weights, the flights (repetitions, flights per layout, the
    layouts' seed) and, unless ``flights_only`` (what one gain's failure count depends on), the gains and z.
    """
    from ..represent.checkpoint import content_hash

    weights = {k: v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
    keys = ("repetitions", "flights") if flights_only else ("gains", "repetitions", "flights", "z")
    config = {"actor": actor.config(), "seed": seed, "settings": {k: getattr(settings, k) for k in keys}}
    return content_hash(weights, config)[:16]


def gain_label(gain: float) -> str:
    """A gain as a JSON key (``repr``, so that every float reads back exactly)."""
    return repr(float(gain))


def gains_to_fly(encoder: FrozenEncoder, settings: CalibrateConfig, done: Mapping[float, int] | None = None
                 ) -> list[float]:
    """The gains :func:`calibrate` flies, largest first: none without a memory or with a single gain (taken as
    it is), else those not in ``done``.
    """
    if memory_inputs(encoder) is None or len(settings.gains) == 1:
        return []
    return [g for g in sorted(settings.gains, reverse=True) if g not in (done or {})]


def calibrate(encoder: FrozenEncoder, actor: Actor, cfg: Config, *, device: torch.device | str = "cpu",
              done: Mapping[float, int] | None = None, on_gain: Callable[[float, int, float], None] | None = None,
              progress: Callable[[float, int], None] | None = None,
              log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fly the validation flights at each of ``cfg.train.calibrate.gains`` and choose one.

    Args:
        encoder: The policy's frozen encoder (a fresh copy flies each gain).
        actor: The trained actor, as the final stage exported it (gain 1).
        cfg: Configuration: ``train.calibrate``, the run seed, the world.
        device: Torch device.
        done: Failure counts of gains already flown (a resumed calibration skips them).
        on_gain: ``on_gain(gain, failures, wall_s)`` after each gain (to save progress).
        progress: ``progress(gain, finished_flights)`` while flying.
        log: Called with one line per gain flown.

    Returns:
        ``{"gain", "failures" {gain_label(gain): count}, "flights" (per gain), "seed", "z", "repetitions",
        "flights_per_layout", "wall_s"}``; without a memory, or with a single gain, nothing is flown,
        ``"flights"`` is 0 and ``"reason"`` says why.
    """
    from ..evaluate.protocol import build_plan, make_protocol
    from ..evaluate.runner import evaluate

    settings = cfg.train.calibrate
    seed = cfg.seed + settings.seed
    columns = memory_inputs(encoder)
    base = {"seed": seed, "z": settings.z, "repetitions": settings.repetitions, "flights_per_layout": settings.flights}
    if columns is None or len(settings.gains) == 1:
        gain = 1.0 if columns is None else float(settings.gains[0])
        return {**base, "gain": gain, "failures": {}, "flights": 0, "wall_s": 0.0,
                "reason": "no memory input" if columns is None else "a single gain"}
    t0 = time.perf_counter()
    failures = {float(g): int(f) for g, f in (done or {}).items() if float(g) in settings.gains}
    left = gains_to_fly(encoder, settings, failures)
    if left:
        spec = make_protocol("validation", seed=seed, repetitions=settings.repetitions, flights=settings.flights)
        plan = build_plan(spec, cfg, workers=1)
    for gain in left:
        t1 = time.perf_counter()
        policy = ActorPolicy(encoder.fresh(), scale_memory_input(actor, columns, gain), f"gain {gain:g}")
        rows, _, _ = evaluate([(policy.name, policy)], plan, cfg, device, samples_per_preset=0,
                              progress=None if progress is None else (lambda _, k, g=gain: progress(g, k)))
        failures[gain] = sum(not r["success"] for r in rows)
        wall_s = time.perf_counter() - t1
        if on_gain is not None:
            on_gain(gain, failures[gain], wall_s)
        if log is not None:
            log(f"calibrate: memory gain {gain:g}: {failures[gain]} of {plan.size} flights failed "
                f"({wall_s / 60:.1f} min)")
    return {**base, "gain": choose_gain(failures, settings.z), "wall_s": time.perf_counter() - t0,
            "failures": {gain_label(g): f for g, f in failures.items()}, "flights": flights_per_gain(settings)}


def applied_calibration(encoder: FrozenEncoder, actor: Actor,
                        result: Mapping[str, Any] | None) -> tuple[Actor, dict[str, Any]]:
    """The actor to export (``result["gain"]`` folded in) and what the manifest records of the calibration.

    ``result`` is the calibrate stage's record (None, for a direct caller without one: exported at gain 1).
    """
    if result is None:
        return actor, {"gain": 1.0, "reason": "not calibrated"}
    record = {k: result[k] for k in ("gain", "failures", "flights", "seed", "z", "reason") if k in result}
    columns = memory_inputs(encoder)
    gain = float(result["gain"])
    if columns is None or gain == 1.0:
        return actor, record
    return scale_memory_input(actor, columns, gain), record


def calibrate_policy(policy_dir, out_dir, cfg: Config, *, device: torch.device | str = "cpu",
                     progress: bool = True, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Calibrate an exported, uncalibrated policy folder and export the result to ``out_dir``.

    For policies whose run folder is gone (the final stage's actor is the folder's ``actor.pt``); a run folder
    calibrates itself with ``cmrl train`` (the calibrate stage). The manifest keeps the training record. The
    flights keep ``train.final_endpoint_clearance_m``, as the calibrate stage's do.
    """
    from pathlib import Path

    from ..agent.manifest import check_camera, read_manifest
    from ..progress import progress_bar
    from .export import export_policy, git_revision

    policy_dir, out_dir = Path(policy_dir), Path(out_dir)
    manifest = read_manifest(policy_dir)
    check_camera(manifest, cfg.camera, str(policy_dir))
    if manifest["kind"] != "actor":
        raise ValueError(f"{policy_dir} is a {manifest['kind']!r} policy; only trained (actor) policies calibrate")
    before = manifest.get("calibration") or {}
    gains = [float(before.get("gain", 1.0)), *(float(g) for g in before.get("member_gains", ()))]
    if any(g != 1.0 for g in gains):
        raise ValueError(f"{policy_dir} is already calibrated (memory gains {', '.join(f'{g:g}' for g in gains)}); "
                         f"calibrate the uncalibrated actor (its run folder's final/actor.pt, with cmrl train)")
    encoder = FrozenEncoder.load(policy_dir / "encoder", camera=cfg.camera, device=device)
    actor = Actor.load(policy_dir / "actor.pt", policy_dir / "actor.json", device)
    with progress_bar(progress) as bar:
        n = flights_per_gain(cfg.train.calibrate) * len(gains_to_fly(encoder, cfg.train.calibrate))
        task = bar.add_task(f"calibrate {policy_dir}", total=n, info="")
        result = calibrate(encoder, actor, cfg.final_stage(), device=device,
                           progress=lambda _, k: bar.advance(task, k), log=log)
    actor, record = applied_calibration(encoder, actor.cpu(), result)
    stage_wall_s = {**manifest.get("stage_wall_s", {}), "calibrate": result["wall_s"]}
    revisions = {**manifest.get("stage_git_revisions", {}), "calibrate": git_revision()}
    report = export_policy(out_dir, encoder, actor, cfg, variant=manifest.get("variant", encoder.variant),
                           curve=policy_dir / "curve.csv", stage_wall_s=stage_wall_s, git_revisions=revisions,
                           summary=manifest.get("training", {}), calibration=record)
    return {**record, **report, "calibrated_from": str(policy_dir)}
