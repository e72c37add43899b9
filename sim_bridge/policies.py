"""Hand-written reference controllers in the policy contract, and their success-rate evaluation.

Policy contract: ``forward(obs: Tensor[B, obs_dim]) -> (mean: Tensor[B, A], std: Tensor[B, A])``, a diagonal
Gaussian in the env's action units; every module here is ``torch.jit.script``-able and TorchScript files are
the deployment format (``export_reference_policies``). Std is a constant set by the ``std`` constructor
argument (default 0.05 action units; 0 gives delta policies). Means are clamped to the action box.

Variants (``reference_policies(scenario, variant, **scenario_kwargs)``):
  * "heterogeneous": agent i gets a controller for its role.
      navigation: steer to its assigned goal index (agents sharing a goal get identical modules);
      joint_passage_size: agent_0 (small) heads for the small gap, agent_1 (big) for the big one;
      joint_passage: both run the same carry controller, but the agent next to the payload (agent_1) uses
        twice the position gain (it drags 5 of the 8 kg);
      wind_flocking: agent_1 the shield moves ahead (north) of agent_0, agent_0 falls in 1 m behind it;
      rowing: left rowers push -clamp(k e), right rowers +clamp(k e) (e the heading error): saturated +-1
        when |e| > 1/k, i.e. two behavioural clusters at W2 distance 2.
  * "homogeneous": one shared module (the same object) for all agents; it cannot observe its role, so:
      navigation: heads to goal 0 (a fixed goal; solves the task only when all agents share goal 0);
      joint_passage_size: carries the rod to the horizontal line heading that needs the least rotation, i.e.
        it assigns gaps by geometry, not size (right about half the time; otherwise the big agent jams in
        the small gap);
      joint_passage: the carry controller with equal gains;
      wind_flocking: keeps 1 m along the current bearing and tracks v* (no shielding formation);
      rowing: every rower plays the left rower's policy -> identical pushes -> zero torque; the boat never
        turns (succeeds only if spawned aligned, and then only once).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .env import make_env


def _wrap(x: Tensor) -> Tensor:
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def _wrap_half(x: Tensor) -> Tensor:
    """Wrap a line-angle difference to [-pi/2, pi/2]."""
    return x - math.pi * torch.round(x / math.pi)


class NavigationPolicy(nn.Module):
    """PD force towards goal ``goal_index`` (or the nearest goal if ``nearest``):
    u = clamp(-kp (p - g) - kd v).

    obs layout: [p, v, p - g_0, ..., p - g_{n_goals-1}]; action: force (N) in [-1, 1]^2.
    """

    def __init__(
        self,
        n_goals: int,
        goal_index: int = 0,
        nearest: bool = False,
        kp: float = 6.0,
        kd: float = 1.5,
        std: float = 0.05,
    ):
        super().__init__()
        if not 0 <= goal_index < n_goals:
            raise ValueError(f"goal_index {goal_index} not in [0, {n_goals})")
        self.n_goals, self.goal_index, self.nearest = int(n_goals), int(goal_index), bool(nearest)
        self.kp, self.kd, self.std = float(kp), float(kd), float(std)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        v = obs[:, 2:4]
        rel = obs[:, 4 : 4 + 2 * self.n_goals].reshape(obs.shape[0], self.n_goals, 2)
        if self.nearest:
            idx = torch.argmin(torch.linalg.vector_norm(rel, dim=2), dim=1)
            sel = rel[torch.arange(obs.shape[0]), idx]
        else:
            sel = rel[:, self.goal_index]
        mean = torch.clamp(-self.kp * sel - self.kd * v, -1.0, 1.0)
        return mean, torch.full_like(mean, self.std)


class CarryPolicy(nn.Module):
    """Rigid-linkage carry controller for the two passage tasks (memoryless, one agent's observation).

    From its observation the agent reconstructs the rod centre c = p + (p_j - p)/2 and heading, picks a phase
    (below the wall: place the rod below the gap at the crossing heading; crossing: drive north through the
    gap; passed: carry to the goal), and computes its own set-point q = c + clampnorm(c_cmd - c, 0.25) +
    L/2 R(delta) (p - c)/|p - c|, with delta = clamp(heading error, +-0.5 rad).
    Force: clamp(kp (q - p) - kd v).
    mode 0 = joint_passage_size (16-D obs), 1 = joint_passage (14-D obs).
    role: -1 role-free (uses line angles only), 0 = agent_0, 1 = agent_1 (full rod heading known).
    """

    def __init__(
        self,
        mode: int,
        role: int = -1,
        kp: float = 6.0,
        kd: float = 2.0,
        std: float = 0.05,
        joint_length: float = 0.52,
    ):
        super().__init__()
        if mode not in (0, 1) or role not in (-1, 0, 1):
            raise ValueError("mode must be 0/1 and role -1/0/1")
        self.mode, self.role = int(mode), int(role)
        self.kp, self.kd, self.std, self.half_len = (
            float(kp),
            float(kd),
            float(std),
            0.5 * float(joint_length),
        )

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        p = obs[:, 0:2]
        v = obs[:, 2:4]
        g = p - obs[:, 4:6]
        if self.mode == 0:
            cb = p - obs[:, 6:8]
            cs = p - obs[:, 8:10]
            thg = torch.atan2(obs[:, 11], obs[:, 10])
            rel = obs[:, 12:14]
        else:
            cb = p - obs[:, 6:8]
            cs = cb
            thg = torch.atan2(obs[:, 9], obs[:, 8])
            rel = obs[:, 10:12]
        c = p + 0.5 * rel
        y_self = p[:, 1]
        y_other = p[:, 1] + rel[:, 1]
        ymin = torch.minimum(y_self, y_other)
        ymax = torch.maximum(y_self, y_other)
        # canonical line angle in [0, pi): the same value for both agents (rel and -rel), so they agree on the
        # rotation sense even at the +-pi/2 tie of a vertical spawn
        alpha = torch.remainder(torch.atan2(rel[:, 1], rel[:, 0]), math.pi)
        if self.role == 0:
            th_rod = torch.atan2(rel[:, 1], rel[:, 0])
        else:
            th_rod = torch.atan2(-rel[:, 1], -rel[:, 0])
        zeros = torch.zeros_like(ymin)
        ones = torch.ones_like(ymin)
        e_post = _wrap_half(thg - alpha)
        if self.mode == 0:
            pc = 0.5 * (cb + cs)
            th_mid = torch.atan2(cb[:, 1] - cs[:, 1], cb[:, 0] - cs[:, 0])
            if self.role >= 0:
                e_pre = _wrap(th_mid - th_rod)
            else:
                e_pre = _wrap_half(th_mid - alpha)
            passed = ymin > 0.25
            transit = ymin > -0.25
            y_low, y_rot, x_lim, y_up, y_clear = -0.3, -0.6, 0.62, 0.45, 0.5
            gate = ones
        else:
            pc = cb
            e_pre = _wrap_half(0.5 * math.pi - alpha)
            passed = ymin > 0.17
            transit = (ymax > -0.145) & (torch.abs(e_pre) < 0.3) & (torch.abs(c[:, 0] - pc[:, 0]) < 0.05)
            y_low, y_rot, x_lim, y_up, y_clear = -0.42, -0.55, 0.65, 0.45, 0.45
            gate = torch.clamp((-c[:, 1] - 0.25) / 0.1, 0.0, 1.0)
        # below the wall
        big_err = torch.abs(e_pre) >= 0.25
        cx_below = torch.where(big_err, torch.clamp(pc[:, 0], -x_lim, x_lim), pc[:, 0])
        cy_below = torch.where(big_err, y_rot * ones, y_low * ones)
        aligned = (
            (torch.abs(e_pre) < 0.08)
            & (torch.abs(c[:, 0] - pc[:, 0]) < 0.02)
            & (torch.abs(c[:, 1] - y_low) < 0.05)
        )
        go = aligned | transit
        cx_pre = torch.where(go, pc[:, 0], cx_below)
        cy_pre = torch.where(go, y_up * ones, cy_below)
        gate_pre = torch.where(go, ones, gate)
        # after the wall
        rot_post = torch.abs(e_post) > 0.25
        cx_post = torch.where(rot_post, torch.clamp(g[:, 0], -x_lim, x_lim), g[:, 0])
        cy_post = torch.where(rot_post, torch.clamp(g[:, 1], min=y_clear), g[:, 1])
        cx = torch.where(passed, cx_post, cx_pre)
        cy = torch.where(passed, cy_post, cy_pre)
        err = torch.where(passed, e_post, e_pre)
        gt = torch.where(passed, ones, gate_pre)
        delta = torch.clamp(err, -0.5, 0.5) * gt + zeros
        dc = torch.stack([cx, cy], dim=1) - c
        dn = torch.linalg.vector_norm(dc, dim=1, keepdim=True)
        dc = dc * torch.clamp(0.25 / (dn + 1e-9), max=1.0)
        u = -rel / (torch.linalg.vector_norm(rel, dim=1, keepdim=True) + 1e-9)
        cd, sd = torch.cos(delta), torch.sin(delta)
        ur = torch.stack([cd * u[:, 0] - sd * u[:, 1], sd * u[:, 0] + cd * u[:, 1]], dim=1)
        q = c + dc + self.half_len * ur
        mean = torch.clamp(self.kp * (q - p) - self.kd * v, -1.0, 1.0)
        return mean, torch.full_like(mean, self.std)


class WindPolicy(nn.Module):
    """Desired-velocity flocking controller: a = clamp(v* + 0.5 kp (position error), +-0.5) m/s.

    role 1 (shield, agent_1): wants to be 1 m north of the other agent; role 0 (sheltered, agent_0): 1 m south
    of it; role -1 (homogeneous): 1 m from the other along the current bearing. obs: [p, v, p_j - p, v_j - v].
    """

    def __init__(self, role: int = -1, kp: float = 1.2, std: float = 0.02):
        super().__init__()
        if role not in (-1, 0, 1):
            raise ValueError("role must be -1, 0 or 1")
        self.role, self.kp, self.std = int(role), float(kp), float(std)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        dp = obs[:, 4:6]
        if self.role == 1:
            target = torch.tensor([0.0, -1.0], dtype=obs.dtype).expand_as(dp)
        elif self.role == 0:
            target = torch.tensor([0.0, 1.0], dtype=obs.dtype).expand_as(dp)
        else:
            target = dp / (torch.linalg.vector_norm(dp, dim=1, keepdim=True) + 1e-9)
        err = dp - target
        vstar = torch.tensor([0.0, 0.5], dtype=obs.dtype).expand_as(dp)
        mean = torch.clamp(vstar + 0.5 * self.kp * err, -0.5, 0.5)
        return mean, torch.full_like(mean, self.std)


class RowingPolicy(nn.Module):
    """Rower on side ``side`` (-1 left, +1 right): mean = side * clamp(gain * e, -1, 1),
    e = wrap(theta_g - theta).

    obs: [cos(theta - theta_g), cos theta, sin theta, cos theta_g, sin theta_g]; the boat torque is
    sum 0.1 (2/n) side_i a_i, so every rower pushes the boat towards the goal heading.
    """

    def __init__(self, side: float, gain: float = 3.0, std: float = 0.05):
        super().__init__()
        if side not in (-1.0, 1.0, -1, 1):
            raise ValueError("side must be -1 (left) or +1 (right)")
        self.side, self.gain, self.std = float(side), float(gain), float(std)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        ct, st, cg, sg = obs[:, 1], obs[:, 2], obs[:, 3], obs[:, 4]
        e = torch.atan2(sg * ct - cg * st, cg * ct + sg * st)
        mean = (self.side * torch.clamp(self.gain * e, -1.0, 1.0)).unsqueeze(1)
        return mean, torch.full_like(mean, self.std)


VARIANTS = ("heterogeneous", "homogeneous")


def reference_policies(
    scenario: str, variant: str = "heterogeneous", std: float | None = None, **scenario_kwargs: Any
) -> list[nn.Module]:
    """One policy module per agent (the same object for every agent in the homogeneous variant)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
    env = make_env(scenario, **scenario_kwargs)
    sc = env.scenario
    n = sc.n_agents
    kw: dict[str, Any] = {} if std is None else {"std": float(std)}
    het = variant == "heterogeneous"
    if scenario == "navigation":
        if het:
            return [NavigationPolicy(sc.n_goals, int(sc.goal_of_agent[i]), **kw) for i in range(n)]
        shared: nn.Module = NavigationPolicy(sc.n_goals, 0, **kw)
    elif scenario == "joint_passage_size":
        if het:
            return [CarryPolicy(0, role=i, joint_length=sc.joint_length, **kw) for i in range(n)]
        shared = CarryPolicy(0, role=-1, joint_length=sc.joint_length, **kw)
    elif scenario == "joint_passage":
        if het:
            return [
                CarryPolicy(1, role=i, kp=6.0 if i == 0 else 12.0, joint_length=sc.joint_length, **kw)
                for i in range(n)
            ]
        shared = CarryPolicy(1, role=-1, joint_length=sc.joint_length, **kw)
    elif scenario == "wind_flocking":
        if het:
            return [WindPolicy(role=i, **kw) for i in range(n)]
        shared = WindPolicy(role=-1, **kw)
    elif scenario == "rowing":
        if het:
            return [RowingPolicy(float(sc.sides[i]), **kw) for i in range(n)]
        shared = RowingPolicy(-1.0, **kw)
    else:
        raise ValueError(f"no reference policy for scenario {scenario!r}")
    return [shared] * n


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

    Returns {"success_rate", "mean_return", "mean_steps", "episodes"} plus, for wind_flocking,
    "mean_shield_factor" (last-window mean, 0 = fully sheltered) and, for rowing, "mean_goals_reached".
    """
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    env = make_env(scenario, **scenario_kwargs)
    pols = reference_policies(scenario, variant, std=std, **scenario_kwargs)
    gen = torch.Generator().manual_seed(seed)
    res = [rollout(env, pols, seed + e, stochastic=stochastic, gen=gen) for e in range(episodes)]
    out: dict[str, Any] = {
        "success_rate": float(np.mean([r["success"] for r in res])),
        "mean_return": float(np.mean([r["return"] for r in res])),
        "mean_steps": float(np.mean([r["steps"] for r in res])),
        "episodes": int(episodes),
    }
    if scenario == "wind_flocking":
        out["mean_shield_factor"] = float(np.mean([r["info"]["mean_shield_factor"] for r in res]))
    if scenario == "rowing":
        out["mean_goals_reached"] = float(np.mean([r["info"]["goals_reached"] for r in res]))
    return out
