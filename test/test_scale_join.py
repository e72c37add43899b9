"""dense_join (snd_monitor.core.dense_join): the vectorised bulk join gives the SampleAssembler's samples."""

from __future__ import annotations

import numpy as np

from snd_monitor.core.dense_join import dense_join
from snd_monitor.core.sampling import SampleAssembler


def _messages(n: int, steps: int, rng):
    team = [f"agent_{i}" for i in range(n)]
    msgs = []
    for s in range(steps):
        for i, p in enumerate(team):
            observed = list(team)
            if s == 2 and i == 1:
                observed.remove("agent_3")  # (agent_3, 2) incomplete
            if s == 3 and i == 0:
                observed.append("agent_4")  # (agent_4, 3) reported twice by agent_0
            if s == 4 and i == 2:
                observed.append("ghost")  # not observable
            rng.shuffle(observed)
            m = len(observed)
            msgs.append((p, observed, [s] * m, rng.normal(size=(m, 2)), rng.uniform(0.1, 1, size=(m, 2))))
    rng.shuffle(msgs)
    return team, msgs


def test_dense_join_equals_the_assembler_on_keys_without_repeats():
    rng = np.random.default_rng(0)
    n, steps = 6, 6
    team, msgs = _messages(n, steps, rng)
    res = dense_join(team, team, msgs)
    asm = SampleAssembler(team, max_pending_steps=50, action_dim=2)
    ref = {}
    for p, observed, st, mu, sd in msgs:
        done, _rejected = asm.add_many(p, observed, st, mu, sd)
        for sample in done:
            assert list(sample.agent_ids) == team
            ref[sample.key] = (sample.mean, sample.std)
    got = {(team[o], int(s)): (res.mean[k], res.std[k]) for k, (o, s) in enumerate(zip(res.observed, res.steps,
                                                                                          strict=True))}
    assert ("agent_3", 2) not in got and ("agent_3", 2) not in ref  # incomplete in both
    assert set(ref) - set(got) == {("agent_4", 3)}  # repeated in the batch: left to the assembler's rules
    for key, (mu, sd) in got.items():
        assert np.array_equal(mu, ref[key][0]) and np.array_equal(sd, ref[key][1]), key
    assert len(got) == n * steps - 2
    # samples sorted by (step, observed); the rest is every entry not in a sample (incomplete, repeated, unknown)
    order = list(zip(res.steps.tolist(), res.observed.tolist(), strict=True))
    assert order == sorted(order)
    entries = sum(len(m[1]) for m in msgs)
    assert len(res.rest) == entries - n * len(got)
    assert len(res.rest) == (n - 1) + (n + 1) + 1


def test_dense_join_empty_and_single_policy():
    res = dense_join(["a"], ["a"], [])
    assert res.mean.shape == (0, 1, 0) and res.rest.size == 0
    res = dense_join(["a"], ["a", "b"], [("a", ["b", "a"], [7, 7], np.ones((2, 3)), np.ones((2, 3)))])
    assert res.mean.shape == (2, 1, 3) and res.steps.tolist() == [7, 7] and res.observed.tolist() == [0, 1]
