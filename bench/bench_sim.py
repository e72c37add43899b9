"""Headless simulator throughput: sim_bridge (pymunk) vs VMAS on the CPU, measured in the same run.

For every scenario: env-steps per second of sim_bridge with the heterogeneous reference policies acting, for
one env and for a batch of 32 envs (32 pymunk worlds stepped in a Python loop, policies evaluated once per
agent on the 32-row batch), and the same for VMAS 1.5.2 (random actions, the VMAS scenario of the same name,
torch CPU, num_envs 1 and 32). Ratios are sim_bridge / VMAS. VMAS has no "rowing" (it exists only on an
unmerged branch), so that row has no VMAS numbers. Run: ``.venv/bin/python bench/bench_sim.py``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sim_bridge import SCENARIOS, make_env  # noqa: E402
from sim_bridge.policies import reference_policies  # noqa: E402

VMAS_NAMES = {
    "navigation": "navigation",
    "joint_passage_size": "joint_passage_size",
    "joint_passage": "joint_passage",
    "wind_flocking": "wind_flocking",
}
BUDGET_S = 2.0  # seconds of stepping per measurement


def bench_ours(name: str, batch: int) -> float:
    envs = [make_env(name) for _ in range(batch)]
    pols = reference_policies(name, "heterogeneous")
    obs = [e.reset(seed=i)[0] for i, e in enumerate(envs)]
    agents = envs[0].possible_agents
    steps = 0
    t0 = time.perf_counter()
    with torch.no_grad():
        while time.perf_counter() - t0 < BUDGET_S:
            acts_per_agent = []
            for i, a in enumerate(agents):
                x = torch.as_tensor(np.stack([o[a] for o in obs]))
                acts_per_agent.append(pols[i](x)[0].numpy())
            for k, e in enumerate(envs):
                o, *_ = e.step({a: acts_per_agent[i][k] for i, a in enumerate(agents)})
                if not e.agents:
                    o, _ = e.reset(seed=steps + k)
                obs[k] = o
            steps += batch
    return steps / (time.perf_counter() - t0)


def bench_vmas(name: str, batch: int) -> float:
    import vmas

    env = vmas.make_env(VMAS_NAMES[name], num_envs=batch, device="cpu", continuous_actions=True, seed=0)
    env.reset()
    gen = torch.Generator().manual_seed(0)
    steps = 0
    t0 = time.perf_counter()
    with torch.no_grad():
        while time.perf_counter() - t0 < BUDGET_S:
            acts = [
                torch.rand((batch, env.get_agent_action_size(a)), generator=gen) * 2 - 1 for a in env.agents
            ]
            acts = [a * float(ag.u_range) for a, ag in zip(acts, env.agents, strict=True)]
            _, _, dones, _ = env.step(acts)
            if dones.any():
                env.reset()
            steps += batch
    return steps / (time.perf_counter() - t0)


def vmas_status() -> str | None:
    """None if VMAS is usable, else the reason it is skipped."""
    try:
        import vmas  # noqa: F401
    except ImportError as e:  # pragma: no cover - depends on the venv
        return f"vmas not importable ({e}); install with `.venv/bin/pip install vmas==1.5.2` (pulls no torch)"
    return None


def main() -> None:
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    skip = vmas_status()
    rows = []
    for name in SCENARIOS:
        ours1, ours32 = bench_ours(name, 1), bench_ours(name, 32)
        v1 = v32 = None
        if skip is None and name in VMAS_NAMES:
            v1, v32 = bench_vmas(name, 1), bench_vmas(name, 32)
        rows.append((name, ours1, v1, ours32, v32))
    fmt = "{:<20} {:>12} {:>12} {:>8} {:>12} {:>12} {:>8}"
    print(
        f"sim_bridge vs VMAS 1.5.2 (CPU, torch threads 1), env-steps/s; ratio = ours / VMAS; "
        f"{BUDGET_S:.0f} s per cell"
    )
    print(fmt.format("scenario", "ours n=1", "vmas n=1", "ratio", "ours n=32", "vmas n=32", "ratio"))

    def f(x):
        return "n/a" if x is None else f"{x:,.0f}"

    def r(a, b):
        return "n/a" if b is None else f"{a / b:.2f}"

    for name, o1, v1, o32, v32 in rows:
        print(fmt.format(name, f(o1), f(v1), r(o1, v1), f(o32), f(v32), r(o32, v32)))
    if skip:
        print(f"VMAS skipped: {skip}")
    print("rowing: VMAS n/a (only on the unmerged VMAS branch rowing_scenario, not in 1.5.2)")
    print(f"total bench time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
