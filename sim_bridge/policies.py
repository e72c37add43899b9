"""Reference controllers of every scenario, their TorchScript export and their success-rate evaluation.

Each scenario's hand-written controllers live in the scenario's own module and are reached through its
``reference_policies(variant, std)`` method (``Scenario`` declares it abstract); this module re-exports the
policy classes (``NavigationPolicy``, ``CarryPolicy``, ``WindPolicy``, ``RowingPolicy``) for existing users.

Policy contract: ``forward(obs: Tensor[B, obs_dim]) -> (mean: Tensor[B, A], std: Tensor[B, A])``, a diagonal
Gaussian in the env's action units; every module is ``torch.jit.script``-able, reads its observation entries
by name through the scenario's ``obs_layout``, and TorchScript files are the deployment format
(``export_reference_policies``). Std is a constant (default 0.05 action units, 0.02 in wind_flocking; 0 gives
delta policies). Means are clamped to the action box. Variants: "heterogeneous" (a controller per role) and
"homogeneous" (one shared module, the same object for every agent, that cannot observe its role); see each
scenario's ``reference_policies`` docstring for what its variants do.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from .core import VARIANTS
from .env import make_env
from .navigation import NavigationPolicy
from .passage import CarryPolicy
from .rowing import RowingPolicy
from .wind_flocking import WindPolicy

__all__ = ["VARIANTS", "CarryPolicy", "NavigationPolicy", "RowingPolicy", "WindPolicy", "evaluate_success",
           "export_reference_policies", "reference_policies", "rollout"]


def reference_policies(
    scenario: str, variant: str = "heterogeneous", std: float | None = None, **scenario_kwargs: Any
) -> list[nn.Module]:
    """One reference policy module per agent of ``make_env(scenario, **scenario_kwargs)``.

    The homogeneous variant gives the same object for every agent; ``std`` None keeps each policy's default.
    """
    return make_env(scenario, **scenario_kwargs).scenario.reference_policies(variant, std)


def export_reference_policies(
    scenario: str, variant: str, out_dir: str | Path, std: float | None = None, **scenario_kwargs: Any
) -> list[Path]:
    """torch.jit.script + torch.jit.save each agent's policy to out_dir/agent_<i>.pt; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, pol in enumerate(reference_policies(scenario, variant, std=std, **scenario_kwargs)):
        path = out / f"agent_{i}.pt"
        torch.jit.save(torch.jit.script(pol.eval()), str(path))
        paths.append(path)
    return paths


@torch.no_grad()
def rollout(
    env, policies: list[nn.Module], seed: int, stochastic: bool = True, gen: torch.Generator | None = None
) -> dict[str, Any]:
    """Run one episode; returns {"return", "steps", "success", "info"} (return = sum of agent_0's rewards)."""
    obs, _ = env.reset(seed=seed)
    total, steps, info = 0.0, 0, {}
    names = env.possible_agents
    while env.agents:
        batch = torch.as_tensor(np.stack([obs[a] for a in names]), dtype=torch.float32)
        acts = {}
        for i, a in enumerate(names):
            mean, std = policies[i](batch[i : i + 1])
            act = mean
            if stochastic:
                act = mean + std * torch.randn(mean.shape, generator=gen)
            acts[a] = act[0].numpy()
        obs, rew, _, _, infos = env.step(acts)
        total += rew[names[0]]
        steps += 1
        info = infos[names[0]]
    return {"return": total, "steps": steps, "success": bool(info.get("success", False)), "info": info}


def evaluate_success(
    scenario: str,
    variant: str = "heterogeneous",
    episodes: int = 20,
    seed: int = 0,
    stochastic: bool = True,
    std: float | None = None,
    **scenario_kwargs: Any,
) -> dict[str, Any]:
    """Success rate of the reference policies over ``episodes`` episodes seeded seed, seed+1, ...

    Returns {"success_rate", "mean_return", "mean_steps", "episodes"} plus the scenario's ``summary_info``
    averages (wind_flocking: "mean_shield_factor", last-window mean, 0 = fully sheltered; rowing:
    "mean_goals_reached").
    """
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    env = make_env(scenario, **scenario_kwargs)
    pols = env.scenario.reference_policies(variant, std)
    gen = torch.Generator().manual_seed(seed)
    res = [rollout(env, pols, seed + e, stochastic=stochastic, gen=gen) for e in range(episodes)]
    out: dict[str, Any] = {
        "success_rate": float(np.mean([r["success"] for r in res])),
        "mean_return": float(np.mean([r["return"] for r in res])),
        "mean_steps": float(np.mean([r["steps"] for r in res])),
        "episodes": int(episodes),
    }
    for key, info_key in env.scenario.summary_info.items():
        out[key] = float(np.mean([r["info"][info_key] for r in res]))
    return out
