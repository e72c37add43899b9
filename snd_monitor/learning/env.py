"""TorchRL environments over the sim_bridge scenarios (pure: no ROS import).

``SimBatchEnv`` is one TorchRL ``EnvBase`` stepping K independent pymunk worlds, each a
``sim_bridge.make_env`` PettingZoo ParallelEnv (the scenarios stay the single source of physics). Batch
size [K]; keys, with n agents, obs dim d and action dim A:

* ``("agents", "observation")`` float32 [K, n, d], ``("agents", "action")`` float32 [K, n, A] (the
  scenario's box; the env clips, so a policy may sample an unsquashed Gaussian),
* ``("agents", "reward")`` float32 [K, n, 1], ``done`` / ``terminated`` / ``truncated`` bool [K, 1],
* ``success`` bool [K, 1]: the scenario's success flag after the step (read at episode ends).

Worlds that finish are reset by TorchRL's ``step_and_maybe_reset`` through ``_reset`` with a mask; the seed of
every reset is drawn from a generator seeded by ``set_seed``, so a rollout started after ``set_seed(s)`` is a
function of ``s`` and the policy only. ``set_live(key, value)`` calls the scenario setter ``set_<key>`` in
every world (``wind``, ``goal_spread``: the parameters that can change during an episode).

``pettingzoo_env`` builds the alternative measured in bench/bench_train.py: TorchRL's ``PettingZooWrapper``
around one ParallelEnv (batch size [], group "agents"), to be batched with ``SerialEnv``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from sim_bridge import SCENARIOS, make_env

GROUP = "agents"


def live_keys(scenario: str) -> list[str]:
    """Scenario parameters that can change live: those with a ``set_<key>`` method on the scenario class."""
    cls = SCENARIOS[scenario]
    return sorted(name[4:] for name in dir(cls) if name.startswith("set_") and name != "set_positions"
                  and callable(getattr(cls, name)))


class SimBatchEnv(EnvBase):
    """K pymunk worlds of one scenario as a batched TorchRL env (see the module docstring for the keys).

    Args:
        scenario: a key of ``sim_bridge.SCENARIOS``.
        scenario_kwargs: constructor kwargs of the scenario (``seed`` is managed here and not allowed).
        num_envs: K, the number of worlds stepped per env step.
        seed: seed of the reset-seed generator (``set_seed`` re-seeds it).
    """

    batch_locked = True

    def __init__(self, scenario: str, scenario_kwargs: dict[str, Any] | None = None, num_envs: int = 1,
                 seed: int = 0):
        kwargs = dict(scenario_kwargs or {})
        if "seed" in kwargs:
            raise ValueError("scenario_kwargs must not set 'seed'; use the env seed")
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(batch_size=torch.Size([num_envs]), device="cpu")
        self.scenario_name = scenario
        self.worlds = [make_env(scenario, **kwargs) for _ in range(num_envs)]
        first = self.worlds[0]
        self.agent_ids = list(first.possible_agents)
        self.n_agents = len(self.agent_ids)
        space = first.action_space(self.agent_ids[0])
        self.obs_dim = int(first.observation_space(self.agent_ids[0]).shape[0])
        self.action_dim = int(space.shape[0])
        self.action_low = float(space.low[0])
        self.action_high = float(space.high[0])
        self.max_steps = int(first.scenario.max_steps)
        k, n = num_envs, self.n_agents
        self.observation_spec = Composite(
            {GROUP: Composite(observation=Unbounded(shape=(k, n, self.obs_dim)), shape=(k, n)),
             "success": Binary(n=1, shape=(k, 1), dtype=torch.bool)}, shape=(k,))
        self.action_spec = Composite(
            {GROUP: Composite(action=Bounded(self.action_low, self.action_high, shape=(k, n, self.action_dim)),
                              shape=(k, n))}, shape=(k,))
        self.reward_spec = Composite({GROUP: Composite(reward=Unbounded(shape=(k, n, 1)), shape=(k, n))},
                                     shape=(k,))
        self.done_spec = Composite({key: Binary(n=1, shape=(k, 1), dtype=torch.bool)
                                    for key in ("done", "terminated", "truncated")}, shape=(k,))
        self._obs = np.zeros((k, n, self.obs_dim), dtype=np.float32)
        self._seed_rng = np.random.default_rng(seed)

    @property
    def num_envs(self) -> int:
        """K, the number of worlds."""
        return len(self.worlds)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_rng = np.random.default_rng(seed)

    def set_live(self, key: str, value: float) -> None:
        """Set a live scenario parameter (``set_<key>``) in every world; raises ValueError for other keys."""
        if key not in live_keys(self.scenario_name):
            raise ValueError(f"{key!r} cannot change live in {self.scenario_name} "
                             f"(live keys: {', '.join(live_keys(self.scenario_name)) or 'none'})")
        for world in self.worlds:
            getattr(world, f"set_{key}")(value)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).numpy()
        for k, world in enumerate(self.worlds):
            if mask is None or mask[k]:
                obs, _ = world.reset(seed=int(self._seed_rng.integers(2**31 - 1)))
                for i, a in enumerate(self.agent_ids):
                    self._obs[k, i] = obs[a]
        k = self.num_envs
        false = torch.zeros(k, 1, dtype=torch.bool)
        return TensorDict({GROUP: TensorDict({"observation": torch.from_numpy(self._obs.copy())},
                                             batch_size=(k, self.n_agents)),
                           "success": false.clone(), "done": false.clone(), "terminated": false.clone(),
                           "truncated": false.clone()}, batch_size=(k,))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action")).detach().numpy().astype(np.float64)
        k, n = self.num_envs, self.n_agents
        rewards = np.zeros((k, n, 1), dtype=np.float32)
        flags = np.zeros((k, 3), dtype=bool)  # terminated, truncated, success
        for w, world in enumerate(self.worlds):
            act = {a: actions[w, i] for i, a in enumerate(self.agent_ids)}
            obs, rew, term, trunc, info = world.step(act)
            first = self.agent_ids[0]
            for i, a in enumerate(self.agent_ids):
                self._obs[w, i] = obs[a]
                rewards[w, i, 0] = rew[a]
            flags[w] = (term[first], trunc[first], bool(info[first].get("success", False)))
        terminated = torch.from_numpy(flags[:, 0:1].copy())
        truncated = torch.from_numpy(flags[:, 1:2].copy())
        return TensorDict({GROUP: TensorDict({"observation": torch.from_numpy(self._obs.copy()),
                                              "reward": torch.from_numpy(rewards)}, batch_size=(k, n)),
                           "success": torch.from_numpy(flags[:, 2:3].copy()), "terminated": terminated,
                           "truncated": truncated, "done": terminated | truncated}, batch_size=(k,))


def pettingzoo_env(scenario: str, scenario_kwargs: dict[str, Any] | None = None, seed: int = 0):
    """TorchRL's ``PettingZooWrapper`` around one sim_bridge ParallelEnv (group "agents", batch size [])."""
    from torchrl.envs import PettingZooWrapper

    par = make_env(scenario, **dict(scenario_kwargs or {}))
    env = PettingZooWrapper(env=par, group_map={GROUP: list(par.possible_agents)}, use_mask=False)
    env.set_seed(seed)
    return env
