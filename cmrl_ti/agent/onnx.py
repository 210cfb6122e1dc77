"""The controller as one ONNX graph: its torch definition and the onnxruntime runner that flies it.

Graph (batch dimension ``B`` dynamic): inputs ``depth_m`` (B, H, W) metres, ``state`` (B, 14) and, for the
memory variants, ``h`` and ``c`` (1, B, hidden) (zeros at an episode start); outputs ``action`` (B, 4) in
[-1, 1] and ``h_out``, ``c_out``. :class:`ControllerGraph` is what ``train/export.py`` traces;
:class:`OnnxPolicy` runs the file as a batched :class:`~cmrl_ti.agent.base.Policy`, carrying the LSTM state
between calls, for deployment and for the export's own torch-vs-onnxruntime check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..represent.encoder import FrozenEncoder, memory_readout
from ..represent.memory import ego_inputs
from ..represent.vae import normalize_depth
from ..task.vec_env import assemble_observation
from .actor import Actor

ONNX_FILE = "policy.onnx"


class ControllerGraph(nn.Module):
    """Encoder + actor with explicit LSTM state (see the module docstring)."""

    def __init__(self, encoder: FrozenEncoder, actor: Actor) -> None:
        super().__init__()
        self.vae, self.memory, self.actor = encoder.vae, encoder.memory, actor
        self.max_range_m, self.memory_features = encoder.max_range_m, encoder.memory_features

    def forward(self, depth_m: torch.Tensor, state: torch.Tensor, *hc: torch.Tensor):
        """``(depth_m, state[, h, c]) -> (action[, h_out, c_out])``."""
        x = normalize_depth(depth_m, self.max_range_m).unsqueeze(1)
        feats = self.vae.encode_mu(x)
        out: tuple[torch.Tensor, ...] = ()
        if self.memory is not None:
            ego = ego_inputs(state) if self.memory.ego_motion else None
            h, (h_out, c_out) = self.memory.step(feats, (hc[0], hc[1]), ego)
            feats = memory_readout(self.memory, self.memory_features, feats, h)
            out = (h_out, c_out)
        action = self.actor(assemble_observation(state, feats)).clamp(-1.0, 1.0)
        return (action, *out)


class OnnxPolicy:
    """An exported ``policy.onnx`` as a batched policy (LSTM state carried between calls).

    Args:
        path: The ``.onnx`` file.
        threads: onnxruntime intra-op threads.
        name: Name shown in results.
    """

    def __init__(self, path: str | Path, threads: int = 1, name: str | None = None) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        # No busy-waiting worker threads: on a loaded companion computer a spinning pool steals the cores the
        # camera driver and the estimator need, and a 10 Hz node gains nothing from it.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        names = [i.name for i in self.session.get_inputs()]
        self.recurrent = "h" in names
        self.hidden_dim = self.session.get_inputs()[names.index("h")].shape[2] if self.recurrent else 0
        self.name = name or str(path)
        self.hc: list[np.ndarray] | None = None
        """LSTM state ``[h, c]``, each (1, B, hidden), after the last call (None before the first)."""

    @classmethod
    def from_folder(cls, folder: str | Path, threads: int = 1) -> OnnxPolicy:
        """The ONNX file of a (verified) policy folder."""
        from .manifest import read_manifest

        manifest = read_manifest(folder)
        return cls(Path(folder) / manifest["params"].get("onnx", ONNX_FILE), threads, name=str(folder))

    def reset(self, mask: torch.Tensor) -> None:
        """Zero the LSTM state where ``mask`` (B,) is True."""
        if self.hc is not None:
            keep = (~mask.cpu().numpy()).astype(np.float32)[None, :, None]
            self.hc = [x * keep for x in self.hc] if len(keep[0]) == self.hc[0].shape[1] else None

    def select(self, env_ids: torch.Tensor) -> None:
        """Keep only the LSTM state of ``env_ids``."""
        if self.hc is not None:
            ids = env_ids.cpu().numpy()
            self.hc = [x[:, ids] for x in self.hc]

    def run(self, depth_m: np.ndarray, state: np.ndarray) -> list[np.ndarray]:
        """One step on float32 arrays: ``[action (B, 4)]`` plus ``h_out, c_out`` for the memory variants."""
        n = depth_m.shape[0]
        feeds = {"depth_m": np.asarray(depth_m, np.float32), "state": np.asarray(state, np.float32)}
        if self.recurrent:
            if self.hc is None or self.hc[0].shape[1] != n:
                self.hc = [np.zeros((1, n, self.hidden_dim), np.float32) for _ in range(2)]
            feeds.update(h=self.hc[0], c=self.hc[1])
        out = self.session.run(None, feeds)
        if self.recurrent:
            self.hc = [out[1], out[2]]
        return out

    def __call__(self, depth_m: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Depth (B, H, W) metres and state (B, 14) -> actions (B, 4) in [-1, 1]."""
        out = self.run(depth_m.detach().cpu().numpy(), state.detach().cpu().numpy())
        return torch.from_numpy(out[0])
