"""Real TorchRL 0.15 actors laid out as BenchMARL builds them, for the import tests (tensordict 0.15.7).

``benchmarl_actor``: IPPO/MAPPO's continuous actor (benchmarl Algorithm._get_policy_for_loss): BenchMARL's
``Mlp`` model (a TensorDictModuleBase holding ``self.mlp = MultiAgentMLP``) -> NormalParamExtractor(scale_mapping)
-> ProbabilisticActor(TanhNormal over the action box, log-prob). ``state_independent_actor``: MultiAgentMLP ->
AddStateIndependentNormalScale -> ProbabilisticActor. Weights are seeded and scaled by 3 so every scale mapping
sees raw values of both signs, small and large.
"""

import numpy as np
import torch
from tensordict.nn import (
    AddStateIndependentNormalScale,
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
)
from torchrl.modules import MultiAgentMLP, ProbabilisticActor, TanhNormal

N_AGENTS, OBS_DIM, ACTION_DIM, CELLS = 3, 5, 2, 16
GROUP = "agents"


class BenchmarlMlp(TensorDictModuleBase):
    """BenchMARL's ``Mlp`` model layout.

    A TensorDictModuleBase holding ``self.mlp = MultiAgentMLP(...)`` that reads (group, "observation") and writes
    (group, "logits") (benchmarl/models/mlp.py).
    """

    def __init__(self, mlp: MultiAgentMLP):
        super().__init__()
        self.in_keys, self.out_keys = [(GROUP, "observation")], [(GROUP, "logits")]
        self.mlp = mlp

    def forward(self, tensordict):
        tensordict.set(self.out_keys[0], self.mlp(tensordict.get(self.in_keys[0])))
        return tensordict


def team_mlp(share_params: bool, out: int, seed: int, n_agents: int = N_AGENTS, obs_dim: int = OBS_DIM
             ) -> MultiAgentMLP:
    torch.manual_seed(seed)
    mlp = MultiAgentMLP(n_agent_inputs=obs_dim, n_agent_outputs=out, n_agents=n_agents, centralised=False,
                        share_params=share_params, depth=2, num_cells=CELLS, activation_class=torch.nn.Tanh)
    with torch.no_grad():  # spread the outputs so every mapping is exercised on both signs, large and small
        for p in mlp.params.values(True, True):
            p.mul_(3.0)
    return mlp


def benchmarl_actor(share_params: bool, mapping: str = "biased_softplus_1.0", seed: int = 0,
                    n_agents: int = N_AGENTS, obs_dim: int = OBS_DIM) -> ProbabilisticActor:
    """IPPO/MAPPO's continuous actor as BenchMARL builds it (Algorithm._get_policy_for_loss).

    Model -> NormalParamExtractor(scale_mapping) -> ProbabilisticActor(TanhNormal over the action box, log-prob).
    """
    model = BenchmarlMlp(team_mlp(share_params, 2 * ACTION_DIM, seed, n_agents, obs_dim))
    extractor = TensorDictModule(NormalParamExtractor(scale_mapping=mapping), in_keys=[(GROUP, "logits")],
                                 out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    return ProbabilisticActor(module=TensorDictSequential(model, extractor), in_keys=[(GROUP, "loc"), (GROUP, "scale")],
                              out_keys=[(GROUP, "action")], distribution_class=TanhNormal,
                              distribution_kwargs={"low": -torch.ones(ACTION_DIM), "high": torch.ones(ACTION_DIM)},
                              return_log_prob=True, log_prob_key=(GROUP, "log_prob"))


def state_independent_actor(share_params: bool, mapping: str = "exp", per_agent_scale: bool = False,
                            seed: int = 0) -> ProbabilisticActor:
    """MultiAgentMLP -> AddStateIndependentNormalScale (std a learned parameter) -> ProbabilisticActor."""
    net = TensorDictModule(team_mlp(share_params, ACTION_DIM, seed), in_keys=[(GROUP, "observation")],
                           out_keys=[(GROUP, "loc_only")])
    shape = (N_AGENTS, ACTION_DIM) if per_agent_scale else (ACTION_DIM,)
    scale = AddStateIndependentNormalScale(shape, scale_mapping=mapping)
    with torch.no_grad():
        scale.state_independent_scale.copy_(torch.linspace(-1.5, 1.0, int(np.prod(shape))).reshape(shape))
    head = TensorDictModule(scale, in_keys=[(GROUP, "loc_only")], out_keys=[(GROUP, "loc"), (GROUP, "scale")])
    return ProbabilisticActor(module=TensorDictSequential(net, head), in_keys=[(GROUP, "loc"), (GROUP, "scale")],
                              out_keys=[(GROUP, "action")], distribution_class=TanhNormal)
