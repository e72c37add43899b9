"""Known policies for the live-node tests: TorchScript affine Gaussians, one distinct policy per seed.

mean = W obs + b, std = S |obs| + s0 (s0 > 0), W/b/S/s0 drawn from numpy seed; ``reference`` recomputes the
distribution in numpy (float64 from the float32 observation), independent of torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

OBS_DIM = 3
ACTION_DIM = 2


def parameters(seed: int, obs_dim: int = OBS_DIM, action_dim: int = ACTION_DIM):
    rng = np.random.default_rng(1000 + seed)
    return (rng.normal(size=(action_dim, obs_dim)).astype(np.float32),
            rng.normal(size=action_dim).astype(np.float32),
            rng.uniform(0, 0.5, size=(action_dim, obs_dim)).astype(np.float32),
            rng.uniform(0.1, 0.6, size=action_dim).astype(np.float32))


def reference(seed: int, obs) -> tuple[np.ndarray, np.ndarray]:
    w, b, s, s0 = (p.astype(np.float64) for p in parameters(seed))
    x = np.asarray(obs, np.float32).astype(np.float64)
    return w @ x + b, s @ np.abs(x) + s0


def write_policy(path: Path, seed: int, declare_dims: bool = True) -> Path:
    import torch

    w, b, s, s0 = (torch.from_numpy(p) for p in parameters(seed))

    class Affine(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(w)
            self.b = torch.nn.Parameter(b)
            self.s = torch.nn.Parameter(s)
            self.s0 = torch.nn.Parameter(s0)
            if declare_dims:
                self.obs_dim = OBS_DIM
                self.action_dim = ACTION_DIM

        def forward(self, obs):
            return obs @ self.w.T + self.b, obs.abs() @ self.s.T + self.s0

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(Affine()), str(path))
    return path


def observation(agent_index: int, step: int, obs_dim: int = OBS_DIM) -> np.ndarray:
    """Deterministic observation of agent ``agent_index`` at ``step`` (float32)."""
    t = 0.1 * step
    return np.array([np.sin(t + agent_index), np.cos(0.7 * t - agent_index), 0.3 * agent_index - 0.5],
                    dtype=np.float32)[:obs_dim]
