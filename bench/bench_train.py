"""Training throughput: ``snd_monitor.learning`` on the pymunk scenarios vs the same trainer on VMAS, same run.

1. Env plumbing (random actions, no learning): frames/s of ``SimBatchEnv`` (one TorchRL EnvBase over K pymunk
   worlds) vs TorchRL's ``SerialEnv`` of K ``PettingZooWrapper``s around the same ParallelEnvs. The trainer uses
   the faster one (SimBatchEnv).
2. Training (frames/s including the PPO update): the same ``Trainer`` (MAPPO, ClipPPOLoss + GAE, het actor,
   hidden 64x64, 3000 frames per iteration, minibatch 1000, 10 SGD epochs) on ``navigation`` and
   ``wind_flocking``, once on SimBatchEnv and once on TorchRL's ``VmasEnv`` (VMAS 1.5.2, the scenario of the
   same name, same number of worlds and episode length). Ratio = ours / VMAS (goal >= 1).

Run: ``.venv/bin/python bench/bench_train.py``.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import torch
from torchrl.envs import ClipTransform, SerialEnv, TransformedEnv
from torchrl.envs.libs.vmas import VmasEnv

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from snd_monitor.learning.env import SimBatchEnv, pettingzoo_env  # noqa: E402
from snd_monitor.learning.ppo import TrainConfig, Trainer  # noqa: E402

FRAMES_PER_BATCH = 3000
ITERATIONS = 2  # measured, after one warm-up iteration
PLUMBING_STEPS = 100
WORLDS = 16


def plumbing(scenario: str) -> tuple[float, float]:
    """(SimBatchEnv frames/s, SerialEnv(PettingZooWrapper) frames/s) with random actions, K = WORLDS."""
    ours = SimBatchEnv(scenario, {}, WORLDS, 0)
    serial = SerialEnv(WORLDS, lambda: pettingzoo_env(scenario))
    rates = []
    for env in (ours, serial):
        env.rollout(5, break_when_any_done=False)
        t0 = time.perf_counter()
        env.rollout(PLUMBING_STEPS, break_when_any_done=False)
        rates.append(PLUMBING_STEPS * WORLDS / (time.perf_counter() - t0))
    serial.close()
    return rates[0], rates[1]


def training(scenario: str, env) -> float:
    """Frames/s of ITERATIONS training iterations (collection + SND + PPO update) after one warm-up."""
    config = TrainConfig(scenario=scenario, model="het", frames_per_batch=FRAMES_PER_BATCH, seed=0)
    trainer = Trainer(config, env=env)
    trainer.iterate()
    t0 = time.perf_counter()
    for _ in range(ITERATIONS):
        trainer.iterate()
    return ITERATIONS * trainer.frames_per_iteration / (time.perf_counter() - t0)


def vmas_env(scenario: str, num_envs: int, max_steps: int):
    """VMAS through TorchRL; sampled actions are clipped to the box first (VMAS asserts, sim_bridge clips)."""
    env = VmasEnv(scenario, num_envs=num_envs, continuous_actions=True, max_steps=max_steps, device="cpu", seed=0)
    space = env.full_action_spec[("agents", "action")].space
    return TransformedEnv(env, ClipTransform(in_keys_inv=[("agents", "action")], low=float(space.low.min()),
                                             high=float(space.high.max())))


def main() -> int:
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    print(f"env plumbing, random actions, frames/s (K = {WORLDS} worlds)")
    print(f"{'scenario':<16}{'SimBatchEnv':>14}{'SerialEnv(PZ)':>16}{'ratio':>8}")
    for scenario in ("navigation", "wind_flocking"):
        a, b = plumbing(scenario)
        print(f"{scenario:<16}{a:>14.0f}{b:>16.0f}{a / b:>8.2f}")
    print(f"\ntraining frames/s incl. PPO update ({FRAMES_PER_BATCH} frames/iteration, het, MAPPO, 64x64)")
    print(f"{'scenario':<16}{'ours':>10}{'VMAS':>10}{'ratio':>8}")
    for scenario in ("navigation", "wind_flocking"):
        ours = SimBatchEnv(scenario, {}, 1, 0)
        k = max(1, FRAMES_PER_BATCH // ours.max_steps)
        mine = training(scenario, SimBatchEnv(scenario, {}, k, 0))
        theirs = training(scenario, vmas_env(scenario, k, ours.max_steps))
        print(f"{scenario:<16}{mine:>10.0f}{theirs:>10.0f}{mine / theirs:>8.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
