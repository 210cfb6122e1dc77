"""The frozen depth feature extractor: one code path for PPO training, evaluation, the dashboard and deployment.

``FrozenEncoder(depth_m (N, H, W), reset (N,)) -> features (N, F)`` implements ``task.vec_env.FeatureExtractor``:
depth / max range (clipped, invalid 0) -> VAE mean (N, n_z) -> for the memory variants, zero the LSTM state of
the environments whose episode restarted, then one LSTM step -> h (N, hidden). Nothing here is trained: the
modules are in eval mode and run under ``torch.inference_mode``.

Variants (paper Section 5.2 ablations; stage 1 of the pipeline uses ``random``):

=========  ===========  ======  ==========================================================
variant    VAE target   LSTM    features
=========  ===========  ======  ==========================================================
vanilla    raw          no      mu (n_z)
carl       CA           no      mu (n_z)
merl       raw          yes     h (hidden)
cmrl       CA           yes     h (hidden)
random     untrained    yes     h of a randomly initialised VAE encoder + LSTM (fixed seed)
=========  ===========  ======  ==========================================================

A saved encoder is a folder with ``encoder.pt`` (state dicts) and ``encoder.json`` (variant, target, resolution,
range, sizes, horizon and a content hash over the weights and that config). Loading verifies the hash and
refuses an encoder made for another resolution, range or variant.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..config import CameraConfig
from ..config.train import MEMORY_FEATURES
from ..fileio import atomic_save, atomic_write_text, sha256_file
from .checkpoint import content_hash
from .memory import Memory, State, ego_inputs, load_memory
from .vae import VAE, load_vae, normalize_depth

ENCODER_FORMAT = "cmrl-encoder/1"
WEIGHTS_FILE = "encoder.pt"
CONFIG_FILE = "encoder.json"
VARIANTS: dict[str, tuple[str | None, bool]] = {
    "vanilla": ("raw", False),
    "carl": ("ca", False),
    "merl": ("raw", True),
    "cmrl": ("ca", True),
    "random": (None, True),
}
"""variant -> (VAE reconstruction target, uses the LSTM)."""


def memory_readout(memory: Memory, mode: str, mu: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """The actor's features from one LSTM step: ``mu`` (N, n_z) VAE means, ``h`` (N, hidden) the new hidden
    state. Shape: (N, hidden) for ``hidden``, (N, 2 n_z) for ``latent_past`` / ``latent_now``, (N, 3 n_z) for
    ``latent_both``, (N, 2 n_z + bins) for ``latent_past_scan``. Used by the encoder and the ONNX graph alike.
    """
    if mode == "hidden":
        return h
    first, last = _HEAD_BLOCKS[mode]  # the head's outputs are [z~_{t-T}, z~_t] (Memory.forward)
    rows = slice(first * memory.latent_dim, last * memory.latent_dim)
    z = torch.nn.functional.linear(h, memory.head.weight[rows], memory.head.bias[rows])
    return torch.cat([mu, z, memory.scan(h)] if mode.endswith("_scan") else [mu, z], dim=-1)


_HEAD_BLOCKS = {"latent_past": (0, 1), "latent_now": (1, 2), "latent_both": (0, 2), "latent_past_scan": (0, 1)}
"""Blocks of n_z rows of the LSTM head (0: z~_{t-T}, 1: z~_t) each ``latent_*`` readout computes, and only those
(half the head's work for one latent)."""


def readout_dim(memory: Memory, mode: str) -> int:
    """Feature size F of :func:`memory_readout` for ``mode``."""
    if mode == "hidden":
        return memory.hidden_dim
    first, last = _HEAD_BLOCKS[mode]
    return memory.latent_dim * (1 + last - first) + (memory.scan_bins if mode.endswith("_scan") else 0)


def _state_dicts(vae: VAE, memory: Memory | None) -> dict[str, Any]:
    return {"vae": vae.state_dict(), "memory": None if memory is None else memory.state_dict()}


class FrozenEncoder:
    """Depth -> frozen VAE mean (-> LSTM hidden state), with per-environment state.

    Args:
        vae: Trained (or random) VAE; its resolution is the encoder's.
        memory: LSTM memory, or ``None`` for the memoryless variants.
        variant: One of :data:`VARIANTS`.
        max_range_m: Camera range the VAE was trained with (depth is divided by it).
        horizon_steps: T the memory was trained with (recorded only; ``None`` without a trained memory).
        memory_features: One of :data:`MEMORY_FEATURES` (only ``hidden`` without a memory).
        device: Torch device for the modules and the state.
    """

    def __init__(self, vae: VAE, memory: Memory | None, *, variant: str, max_range_m: float,
                 horizon_steps: int | None = None, memory_features: str = "hidden",
                 device: torch.device | str = "cpu") -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown encoder variant {variant!r}; known: {', '.join(VARIANTS)}")
        target, uses_memory = VARIANTS[variant]
        if uses_memory != (memory is not None):
            raise ValueError(f"variant {variant!r} {'needs' if uses_memory else 'takes no'} LSTM memory")
        if memory is not None and memory.latent_dim != vae.latent_dim:
            raise ValueError(f"memory input {memory.latent_dim} != VAE latent size {vae.latent_dim}")
        if max_range_m <= 0:
            raise ValueError(f"max_range_m must be positive, got {max_range_m}")
        if memory_features not in MEMORY_FEATURES or (memory is None and memory_features != "hidden"):
            raise ValueError(f"memory_features must be one of {', '.join(MEMORY_FEATURES)} (hidden without an "
                             f"LSTM), got {memory_features!r} for variant {variant!r}")
        if memory_features.endswith("_scan") and not (memory is not None and memory.scan_bins):
            raise ValueError(f"memory_features {memory_features!r} needs an LSTM trained with a scan head "
                             "(represent.memory.scan_bins > 0)")
        self.device = torch.device(device)
        # channels_last: oneDNN's fast path for these small convolutions on CPU (same numbers either way).
        self.vae = vae.to(self.device, memory_format=torch.channels_last).eval().requires_grad_(False)
        self.memory = None if memory is None else memory.to(self.device).eval().requires_grad_(False)
        self.variant, self.target = variant, target
        self.max_range_m = float(max_range_m)
        self.horizon_steps = horizon_steps
        self.height_px, self.width_px = vae.height_px, vae.width_px
        self.memory_features = memory_features
        if memory is None:
            self.feature_dim = vae.latent_dim
        else:
            self.feature_dim = readout_dim(memory, memory_features)
        """F: latent_dim without the LSTM; with it :func:`readout_dim` (hidden_dim for ``hidden``)."""
        self.memory_columns: slice | None = None if memory is None else (
            slice(0, self.feature_dim) if memory_features == "hidden" else slice(vae.latent_dim, self.feature_dim))
        """Columns of the features that come from the LSTM (all of ``hidden``, the head's latents of the
        ``latent_*`` readouts after ``mu_t``); ``None`` without a memory."""
        self._state: State | None = None

    # ------------------------------------------------------------------------------------------------------------------
    @classmethod
    def random(cls, height: int, width: int, max_range_m: float, seed: int, latent_dim: int = 64,
               hidden_dim: int = 256, *, device: torch.device | str = "cpu") -> FrozenEncoder:
        """The stage-1 encoder: a randomly initialised VAE encoder + LSTM, frozen, from a fixed seed."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            vae = VAE(height, width, latent_dim)
            memory = Memory(latent_dim, hidden_dim)
        return cls(vae, memory, variant="random", max_range_m=max_range_m, device=device)

    @classmethod
    def from_checkpoints(cls, vae_path: str | Path, memory_path: str | Path | None = None, *, variant: str,
                         device: torch.device | str = "cpu") -> FrozenEncoder:
        """Assemble an encoder from ``train_vae`` / ``train_memory`` outputs (``vae.pt``, ``memory.pt``)."""
        if variant not in VARIANTS or variant == "random":
            raise ValueError(f"variant must be one of vanilla, carl, merl, cmrl, got {variant!r}")
        target, uses_memory = VARIANTS[variant]
        vae, vmeta = load_vae(vae_path, device)
        if vmeta.get("target", target) != target:
            raise ValueError(f"{vae_path} reconstructs {vmeta['target']!r} images; variant {variant!r} needs "
                             f"a VAE trained on {target!r} targets")
        memory, horizon = None, None
        if uses_memory:
            if memory_path is None:
                raise ValueError(f"variant {variant!r} needs a memory checkpoint (memory.pt)")
            memory, mmeta = load_memory(memory_path, device)
            if mmeta["vae_sha256"] != sha256_file(vae_path):
                raise ValueError(f"{memory_path} was trained on another VAE than {vae_path}")
            horizon = mmeta["horizon_steps"]
        elif memory_path is not None:
            raise ValueError(f"variant {variant!r} takes no memory, got {memory_path}")
        return cls(vae, memory, variant=variant, max_range_m=vmeta["max_range_m"], horizon_steps=horizon,
                   device=device)

    # ------------------------------------------------------------------------------------------------------------------
    def __call__(self, depth_m: torch.Tensor, reset: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """Features for ``depth_m`` Shape: (N, H, W) metres; ``reset`` (N,) bool marks episode starts; ``state``
        (N, 14), the step's ``s_t``, required by a memory that reads the ego-motion (ignored by others).

        Returns:
            Shape: (N, F), a normal (non-inference) tensor on the encoder's device.
        """
        n = depth_m.shape[0]
        if depth_m.dim() != 3 or tuple(depth_m.shape[1:]) != (self.height_px, self.width_px):
            raise ValueError(f"depth must have shape (N, {self.height_px}, {self.width_px}) for this encoder, "
                             f"got {tuple(depth_m.shape)}")
        if reset.shape != (n,) or reset.dtype != torch.bool:
            raise ValueError(f"reset must be a ({n},) bool tensor, got {tuple(reset.shape)} {reset.dtype}")
        with torch.inference_mode():
            x = normalize_depth(depth_m.to(self.device), self.max_range_m).unsqueeze(1)
            mu = self.vae.encode_mu(x.contiguous(memory_format=torch.channels_last))
            if self.memory is None:
                feats = mu
            else:
                if self._state is None:
                    self._state = self.memory.zero_state(n, self.device)
                elif self._state[0].shape[1] != n:
                    raise ValueError(f"the encoder holds state for {self._state[0].shape[1]} environments, got "
                                     f"{n}: call select(env_ids) when the batch shrinks, or reset_all()")
                keep = (~reset.to(self.device)).to(mu.dtype).view(1, n, 1)
                hc = (self._state[0] * keep, self._state[1] * keep)
                ego = None
                if self.memory.ego_motion:
                    if state is None or state.shape != (n, 14):
                        raise ValueError(f"this encoder's memory reads the ego-motion: pass the ({n}, 14) state, "
                                         f"got {None if state is None else tuple(state.shape)}")
                    ego = ego_inputs(state.to(self.device))
                h, self._state = self.memory.step(mu, hc, ego)
                feats = memory_readout(self.memory, self.memory_features, mu, h)
        return feats.clone()  # outside inference mode: a normal tensor that autograd code may use

    def reconstruct(self, depth_m: torch.Tensor, env_ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """What the frozen decoder makes of what the encoder holds, for the environments ``env_ids`` (B,).

        ``vae_m``: the VAE's reconstruction of ``depth_m`` (B, H, W) (the frames of those environments); with an
        LSTM whose state covers them, also ``past_m`` and ``now_m``, its reconstructions of the frames at
        ``t - T`` and ``t`` from the current state (the step just taken). All (B, H, W) metres. Changes no state.
        """
        r = self.max_range_m
        with torch.inference_mode():
            x = normalize_depth(depth_m.to(self.device), r).unsqueeze(1)
            mu = self.vae.encode_mu(x.contiguous(memory_format=torch.channels_last))
            out = {"vae_m": self.vae.decode(mu)[:, 0] * r}
            ids = env_ids.to(self.device)
            if self.memory is not None and self._state is not None and self._state[0].shape[1] > int(ids.max()):
                z_past, z_now = self.memory.head(self._state[0][0, ids]).split(self.memory.latent_dim, dim=-1)
                out["past_m"] = self.vae.decode(z_past)[:, 0] * r
                out["now_m"] = self.vae.decode(z_now)[:, 0] * r
        return out

    def reset(self, mask: torch.Tensor) -> None:
        """Zero the LSTM state of the environments where ``mask`` (N,) is True."""
        if self._state is not None:
            with torch.inference_mode():
                keep = (~mask.to(self.device)).to(self._state[0].dtype).view(1, -1, 1)
                self._state = (self._state[0] * keep, self._state[1] * keep)

    def select(self, env_ids: torch.Tensor) -> None:
        """Keep only the state of ``env_ids`` (long indices, in that order): the batch shrank to those."""
        if self._state is not None:
            with torch.inference_mode():
                ids = env_ids.to(self.device)
                self._state = (self._state[0][:, ids], self._state[1][:, ids])

    def fresh(self) -> FrozenEncoder:
        """A second encoder on the same (frozen) weights with its own, empty per-environment state."""
        return self.with_memory_features(self.memory_features)

    def with_memory_features(self, mode: str) -> FrozenEncoder:
        """An encoder on the same weights and device handing the actor ``mode`` (:data:`MEMORY_FEATURES`), with
        its own empty state. Memoryless encoders accept only ``hidden``.
        """
        return FrozenEncoder(self.vae, self.memory, variant=self.variant, max_range_m=self.max_range_m,
                             horizon_steps=self.horizon_steps, memory_features=mode, device=self.device)

    def reset_all(self) -> None:
        """Forget all state; the next call sizes it to its batch."""
        self._state = None

    # ------------------------------------------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """What ``encoder.json`` records (without the hash)."""
        return {"format": ENCODER_FORMAT, "variant": self.variant, "target": self.target,
                "height_px": self.height_px, "width_px": self.width_px, "max_range_m": self.max_range_m,
                "latent_dim": self.vae.latent_dim, "vae_channels": list(self.vae.channels),
                "hidden_dim": None if self.memory is None else self.memory.hidden_dim,
                "horizon_steps": self.horizon_steps, "feature_dim": self.feature_dim,
                # recorded only away from the paper's choice, so that older encoders keep their content hash
                **({} if self.memory_features == "hidden" else {"memory_features": self.memory_features}),
                **({"scan_bins": self.memory.scan_bins} if self.memory is not None and self.memory.scan_bins else {}),
                **({"ego_motion": True} if self.memory is not None and self.memory.ego_motion else {})}

    def save(self, folder: str | Path) -> Path:
        """Write ``encoder.pt`` and ``encoder.json`` into ``folder`` (created); returns the folder."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        weights = _state_dicts(self.vae, self.memory)
        weights["vae"] = {k: v.contiguous() for k, v in weights["vae"].items()}  # plain layout on disk
        cfg = self.config()
        cfg["content_sha256"] = content_hash(weights, cfg)
        atomic_save(weights, folder / WEIGHTS_FILE)
        atomic_write_text(folder / CONFIG_FILE, json.dumps(cfg, indent=2, sort_keys=True) + "\n")
        return folder

    @classmethod
    def load(cls, folder: str | Path, *, camera: CameraConfig, variant: str | None = None,
             device: torch.device | str = "cpu") -> FrozenEncoder:
        """Load a saved encoder for ``camera``; ``variant``, when given, must match the saved one.

        Raises:
            ValueError: missing files, a failed hash check, or a resolution / range / variant mismatch (the
                message names both values).
        """
        folder = Path(folder)
        cfg_path, w_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
        if not cfg_path.is_file() or not w_path.is_file():
            raise ValueError(f"{folder} is not an encoder folder: it needs {CONFIG_FILE} and {WEIGHTS_FILE}")
        try:
            cfg = json.loads(cfg_path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{cfg_path}: not valid JSON: {exc}") from None
        if cfg.get("format") != ENCODER_FORMAT:
            raise ValueError(f"{cfg_path}: \"format\" must be {ENCODER_FORMAT!r}, got {cfg.get('format')!r}")
        if (cfg["width_px"], cfg["height_px"]) != (camera.width_px, camera.height_px):
            raise ValueError(f"encoder in {folder} was trained at {cfg['width_px']}x{cfg['height_px']}, the camera "
                             f"is {camera.width_px}x{camera.height_px} (profile {camera.profile!r})")
        if float(cfg["max_range_m"]) != float(camera.max_range_m):
            raise ValueError(f"encoder in {folder} was trained with a max range of {cfg['max_range_m']} m, the "
                             f"camera's is {camera.max_range_m} m (profile {camera.profile!r})")
        if variant is not None and cfg["variant"] != variant:
            raise ValueError(f"encoder in {folder} is variant {cfg['variant']!r}, expected {variant!r}")
        try:
            weights = torch.load(w_path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a truncated or overwritten file: say which, not a zip error
            raise ValueError(f"{w_path} cannot be read ({exc}); the encoder folder is corrupted") from None
        if content_hash(weights, cfg) != cfg.get("content_sha256"):
            raise ValueError(f"encoder in {folder} fails its content hash check (weights or {CONFIG_FILE} were "
                             f"modified); re-export it")
        vae = VAE(cfg["height_px"], cfg["width_px"], cfg["latent_dim"], channels=tuple(cfg["vae_channels"]))
        vae.load_state_dict(weights["vae"])
        memory = None
        if cfg["hidden_dim"] is not None:
            memory = Memory(cfg["latent_dim"], cfg["hidden_dim"], int(cfg.get("scan_bins", 0)),
                            bool(cfg.get("ego_motion", False)))
            memory.load_state_dict(weights["memory"])
        return cls(vae, memory, variant=cfg["variant"], max_range_m=cfg["max_range_m"],
                   horizon_steps=cfg["horizon_steps"], memory_features=cfg.get("memory_features", "hidden"),
                   device=device)
