"""The learned controller: frozen encoder + actor MLP, as training, evaluation, the dashboard and deployment use it.

:class:`Actor` is the deterministic part of rsl-rl's actor (observation normaliser + MLP, the Gaussian's mean)
in a plain module with no rsl-rl dependency at inference. :class:`ActorPolicy` joins a
:class:`~cmrl_ti.represent.encoder.FrozenEncoder` and an :class:`Actor` into the batched
:class:`~cmrl_ti.agent.base.Policy` interface; its observation is built by
:func:`cmrl_ti.task.vec_env.assemble_observation`, the function the training environment uses, so the two
never drift apart. :func:`load_actor_policy` is the ``actor`` folder kind. :func:`average_actors` joins
several actors into one that outputs their mean (a seed ensemble, ``cmrl train ensemble``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..config import Config
from ..fileio import atomic_save, atomic_write_text
from ..represent.checkpoint import content_hash
from ..represent.encoder import FrozenEncoder
from ..task.navigation import OBS_DIM
from ..task.vec_env import assemble_observation

ACTOR_FORMAT = "cmrl-actor/1"
ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "tanh": nn.Tanh}


class Actor(nn.Module):
    """``(obs - mean) / (std + eps)`` then an MLP; outputs the action mean (unclipped).

    Args:
        obs_dim: Observation size, 14 + F.
        hidden_dims: Hidden layer sizes.
        activation: ``relu``, ``elu`` or ``tanh``.
        action_dim: 4 (a_x, a_y, a_z, yaw rate), normalised.
        eps: The normaliser's epsilon (rsl-rl's ``EmpiricalNormalization`` uses 1e-2).
    """

    def __init__(self, obs_dim: int, hidden_dims: tuple[int, ...], activation: str = "relu", action_dim: int = 4,
                 eps: float = 1e-2) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)}, got {activation!r}")
        self.obs_dim, self.hidden_dims, self.activation = obs_dim, tuple(hidden_dims), activation
        self.action_dim, self.eps = action_dim, eps
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        layers: list[nn.Module] = []
        d = obs_dim
        for h in hidden_dims:
            layers += [nn.Linear(d, h), ACTIVATIONS[activation]()]
            d = h
        layers.append(nn.Linear(d, action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Shape: (N, obs_dim) -> (N, action_dim)."""
        return self.mlp((obs - self.obs_mean) / (self.obs_std + self.eps))

    @classmethod
    def from_rsl_rl(cls, model: nn.Module) -> Actor:
        """Copy the deterministic path of an rsl-rl ``MLPModel`` actor (normaliser statistics and weights)."""
        linears = [m for m in model.mlp if isinstance(m, nn.Linear)]
        acts = [m for m in model.mlp if not isinstance(m, nn.Linear)]
        name = next((k for k, v in ACTIVATIONS.items() if acts and isinstance(acts[0], v)), "relu")
        actor = cls(linears[0].in_features, tuple(m.out_features for m in linears[:-1]), name,
                    linears[-1].out_features)
        for dst, src in zip((m for m in actor.mlp if isinstance(m, nn.Linear)), linears):
            dst.load_state_dict(src.state_dict())
        norm = model.obs_normalizer
        if hasattr(norm, "_mean"):
            actor.obs_mean.copy_(norm._mean.reshape(-1))
            actor.obs_std.copy_(norm._std.reshape(-1))
            actor.eps = float(norm.eps)
        return actor.to(linears[0].weight.device)

    def config(self) -> dict[str, Any]:
        """What ``actor.json`` records (without the hash)."""
        return {"format": ACTOR_FORMAT, "obs_dim": self.obs_dim, "hidden_dims": list(self.hidden_dims),
                "activation": self.activation, "action_dim": self.action_dim, "eps": self.eps}

    def save(self, weights_path: str | Path, config_path: str | Path) -> None:
        """Write the weights and ``actor.json`` (with a content hash over both)."""
        weights = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        cfg = self.config()
        cfg["content_sha256"] = content_hash(weights, cfg)
        atomic_save(weights, weights_path)
        atomic_write_text(config_path, json.dumps(cfg, indent=2, sort_keys=True) + "\n")

    @classmethod
    def load(cls, weights_path: str | Path, config_path: str | Path, device: torch.device | str = "cpu") -> Actor:
        """Load a saved actor, checking its content hash."""
        cfg = json.loads(Path(config_path).read_text())
        if cfg.get("format") != ACTOR_FORMAT:
            raise ValueError(f"{config_path}: \"format\" must be {ACTOR_FORMAT!r}, got {cfg.get('format')!r}")
        weights = torch.load(weights_path, map_location="cpu", weights_only=True)
        if content_hash(weights, cfg) != cfg.get("content_sha256"):
            raise ValueError(f"{weights_path} fails its content hash check; re-export the policy")
        actor = cls(cfg["obs_dim"], tuple(cfg["hidden_dims"]), cfg["activation"], cfg["action_dim"], cfg["eps"])
        actor.load_state_dict(weights)
        return actor.to(device).eval().requires_grad_(False)


def average_actors(actors: Sequence[Actor]) -> Actor:
    """One :class:`Actor` whose output is the mean of ``actors``' outputs (an ensemble, exactly, up to float error).

    The members sit side by side in block-diagonal layers (hidden sizes add up), each member's normaliser
    folded into its first layer relative to a shared one: the members' mean ``obs_mean`` and ``obs_std``
    (so that :func:`~cmrl_ti.train.calibrate.scale_memory_input` still scales around a normaliser mean). The
    last layer averages. The result is a plain actor: saving, ONNX export, evaluation and deployment fly it
    through the same code as any other.

    Args:
        actors: Two or more actors with the same ``obs_dim``, ``action_dim``, activation and depth.
    """
    actors = list(actors)
    if len(actors) < 2:
        raise ValueError(f"an ensemble needs at least two actors, got {len(actors)}")
    first = actors[0]
    for a in actors[1:]:
        if (a.obs_dim, a.action_dim, a.activation, len(a.hidden_dims)) != (
                first.obs_dim, first.action_dim, first.activation, len(first.hidden_dims)):
            raise ValueError("the actors differ in inputs, outputs, activation or depth: "
                             f"{first.config()} vs {a.config()}")
    k = len(actors)
    out = Actor(first.obs_dim, tuple(sum(a.hidden_dims[i] for a in actors) for i in range(len(first.hidden_dims))),
                first.activation, first.action_dim, eps=first.eps)
    mean = torch.stack([a.obs_mean.double().cpu() for a in actors]).mean(0)
    std = torch.stack([a.obs_std.double().cpu() for a in actors]).mean(0)
    out.obs_mean.copy_(mean)
    out.obs_std.copy_(std)
    dst = [m for m in out.mlp if isinstance(m, nn.Linear)]
    with torch.no_grad():
        for layer in dst:
            layer.weight.zero_()
            layer.bias.zero_()
        row = [0] * len(dst)  # where the next member's block starts in each layer's outputs
        for a in actors:
            src = [m for m in a.mlp if isinstance(m, nn.Linear)]
            col = 0
            for i, (d, s) in enumerate(zip(dst, src)):
                w, b = s.weight.double().cpu(), s.bias.double().cpu()
                if i == 0:  # (x - m_a) / (s_a + e_a) = (x - m) / (s + e) * r + (m - m_a) / (s_a + e_a)
                    scale = 1.0 / (a.obs_std.double().cpu() + a.eps)
                    b = b + w @ ((mean - a.obs_mean.double().cpu()) * scale)
                    w = w * (scale * (std + out.eps))
                if i == len(dst) - 1:
                    d.weight[:, col:col + w.shape[1]] += (w / k).to(d.weight.dtype)
                    d.bias += (b / k).to(d.bias.dtype)
                else:
                    rows = slice(row[i], row[i] + w.shape[0])
                    cols = slice(None) if i == 0 else slice(col, col + w.shape[1])
                    d.weight[rows, cols] = w.to(d.weight.dtype)
                    d.bias[rows] = b.to(d.bias.dtype)
                    col = row[i]
                    row[i] += w.shape[0]
    return out.to(first.obs_mean.device).eval()


class ActorPolicy:
    """Encoder + actor as a batched :class:`~cmrl_ti.agent.base.Policy` (actions clipped to [-1, 1]).

    Args:
        encoder: Frozen encoder; its per-environment state belongs to this policy (do not share it with a
            training environment: use :meth:`FrozenEncoder.fresh` for a second one on the same weights).
        actor: The actor; its input must be ``14 + encoder.feature_dim``.
        name: Name shown in results.
    """

    def __init__(self, encoder: FrozenEncoder, actor: Actor, name: str = "actor") -> None:
        if actor.obs_dim != OBS_DIM + encoder.feature_dim:
            raise ValueError(f"actor takes {actor.obs_dim} inputs, the encoder gives {OBS_DIM} + "
                             f"{encoder.feature_dim}")
        self.encoder, self.actor, self.name = encoder, actor.eval(), name

    def reset(self, mask: torch.Tensor) -> None:
        """Zero the memory of the environments where ``mask`` (N,) is True (all True: forget everything)."""
        if bool(mask.all()):
            self.encoder.reset_all()
        else:
            self.encoder.reset(mask)

    def select(self, env_ids: torch.Tensor) -> None:
        """The batch shrank to ``env_ids``: keep only their memory."""
        self.encoder.select(env_ids)

    def __call__(self, depth_m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Depth (N, H, W) metres and state (N, 14) -> actions (N, 4) in [-1, 1]."""
        no_reset = torch.zeros(depth_m.shape[0], dtype=torch.bool, device=depth_m.device)
        feats = self.encoder(depth_m, no_reset, state)
        with torch.inference_mode():
            obs = assemble_observation(state.to(feats.device), feats)
            return self.actor(obs).clamp(-1.0, 1.0)


def load_actor_policy(cfg: Config, device: torch.device | str, params: dict[str, Any],
                      folder: str | Path) -> ActorPolicy:
    """The ``actor`` folder kind: encoder + actor from a (verified) policy folder."""
    folder = Path(folder)
    enc = FrozenEncoder.load(folder / params.get("encoder", "encoder"), camera=cfg.camera, device=device)
    actor = Actor.load(folder / params.get("actor", "actor.pt"), folder / params.get("actor_config", "actor.json"),
                       device)
    return ActorPolicy(enc, actor, name=str(folder))
