"""SampleAssembler.add_many: its inlined fast path equals the entry-by-entry rules (``_place``).

Two assemblers get the same random hostile message stream (resets, stale and future steps, duplicates, steps
mixed within a message, unknown and repeated ids, NaN / negative std rows, a wrong action dimension, team
changes, expiry); in one the fast path is switched off, so every entry goes through ``_place``. After every
message the samples, the rejections (reason, row) and the whole internal state must be equal.
"""

from __future__ import annotations

import numpy as np
import pytest

from snd_monitor.core.sampling import SampleAssembler


def _state(asm: SampleAssembler):
    pending = {k: (e.step, {p: (r[0].tolist(), r[1].tolist()) for p, r in e.rows.items()})
               for k, e in asm._pending.items()}
    return (asm.team, asm.observable, dict(asm.rejections), asm.expired, dict(asm.expired_missing), asm.completed,
            asm.resets, asm.discarded_by_reset, asm.episode, asm.newest_step, asm._episode_start, asm.action_dim,
            pending, {s: set(v) for s, v in asm._by_step.items()}, dict(asm._done),
            {s: list(v) for s, v in asm._done_by_step.items()}, dict(asm._streams), dict(asm._stream_top),
            asm._old_streams, dict(asm._claims), asm.settled_step())


def _message(rng, team, observable, clock):
    """(policy, observed, steps, mean, std) for one hostile message; ``clock`` {policy: its next step}."""
    roll = rng.random()
    behind = min(team, key=lambda p: clock.get(p, 0))  # mostly the policy furthest behind: a live team
    policy = behind if rng.random() < 0.85 else str(rng.choice(team)) if rng.random() > 0.1 else "intruder"
    observed = list(observable)
    if rng.random() < 0.1:
        observed.append(str(rng.choice(observed)))  # a repeated id
    if rng.random() < 0.05:
        observed.append("ghost")
    rng.shuffle(observed)
    observed = observed[: int(rng.integers(1, len(observed) + 1))] if rng.random() < 0.3 else observed
    m = len(observed)
    step = clock.setdefault(policy, 0)
    if roll < 0.01:
        for p in clock:
            clock[p] = int(rng.integers(0, 3))  # a team reset (this stream first)
        step = clock[policy]
    elif roll < 0.05:
        step = max(0, step - int(rng.integers(1, 80)))  # old: stale or a reset
    elif roll < 0.07:
        step = step + int(rng.integers(50, 10**6))  # far future
    elif roll < 0.1:
        step = max(0, step - 1)  # a repeat
    else:
        clock[policy] = step + 1
    steps = [step] * m
    if rng.random() < 0.15:
        steps = [step + int(rng.integers(-2, 3)) for _ in range(m)]  # mixed steps
    if rng.random() < 0.02:
        steps[0] = -1
    a = 2 if rng.random() > 0.02 else 3
    mean = rng.normal(size=(m, a))
    std = rng.uniform(0.1, 1.0, size=(m, a))
    if rng.random() < 0.05:
        mean[int(rng.integers(m)), 0] = np.nan
    if rng.random() < 0.05:
        std[int(rng.integers(m)), 0] = -1.0
    if rng.random() < 0.3:
        steps = np.asarray(steps, dtype=np.int64)
    return policy, observed, steps, mean, std


@pytest.mark.parametrize("seed", range(12))
def test_fast_path_equals_entry_by_entry_on_hostile_streams(seed):
    rng = np.random.default_rng(seed)
    team = [f"r{i}" for i in range(int(rng.integers(2, 6)))]
    kwargs = {"max_pending_steps": int(rng.integers(3, 30)), "reset_jump": int(rng.integers(0, 6)),
              "max_step_jump": int(rng.integers(5, 60))}
    fast = SampleAssembler(team, **kwargs)
    slow = SampleAssembler(team, **kwargs)
    slow._fast_path = False  # every entry through _place
    placed = [0]
    original = fast._place

    def counting(*args):
        out = original(*args)  # (a rejection raises: not counted)
        placed[0] += 1
        return out

    fast._place = counting
    accepted = 0
    observable = list(team)
    clock: dict[str, int] = {}
    for _ in range(400):
        if rng.random() < 0.02:  # a team change: a policy leaves or comes back
            current = list(fast.team)
            if len(current) > 1 and rng.random() < 0.5:
                current.remove(str(rng.choice(current)))
            else:
                current = list(team)
            done_f, done_s = fast.set_team(current, observable=team), slow.set_team(current, observable=team)
            assert [s.key for s in done_f] == [s.key for s in done_s]
            observable = list(team)
        if rng.random() < 0.02:
            top = max(clock.values(), default=0) + 5
            assert fast.expire(top) == slow.expire(top)
        msg = _message(rng, list(fast.team), observable, clock)
        got_f, rej_f = fast.add_many(*msg)
        got_s, rej_s = slow.add_many(*msg)
        accepted += len(msg[1]) - len(rej_f)
        assert [(r.reason, r.index, r.detail) for r in rej_f] == [(r.reason, r.index, r.detail) for r in rej_s]
        assert len(got_f) == len(got_s)
        for a, b in zip(got_f, got_s, strict=True):
            assert (a.key, a.step, a.agent_ids, a.episode) == (b.key, b.step, b.agent_ids, b.episode)
            assert np.array_equal(a.mean, b.mean) and np.array_equal(a.std, b.std)
        assert _state(fast) == _state(slow)
    assert accepted - placed[0] > 0  # accepted entries that took the fast path (most, on a clean stream: below)
    assert fast.completed > 20 or kwargs["reset_jump"] == 0  # (then every repeat is a reset)
    assert fast.resets + sum(fast.rejections.values()) > 10


def test_a_clean_team_stream_takes_the_fast_path():
    team = [f"r{i}" for i in range(8)]
    fast, slow = SampleAssembler(team), SampleAssembler(team)
    slow._fast_path = False
    placed = [0]
    original = fast._place

    def counting(*args):
        placed[0] += 1
        return original(*args)

    fast._place = counting
    rng = np.random.default_rng(5)
    for step in range(30):
        for p in rng.permutation(team).tolist():
            msg = (p, team, [step] * 8, rng.normal(size=(8, 2)), rng.uniform(0.1, 1, size=(8, 2)))
            got_f, _ = fast.add_many(*msg)
            got_s, _ = slow.add_many(*msg)
            assert [(s.key, s.mean.tolist()) for s in got_f] == [(s.key, s.mean.tolist()) for s in got_s]
    assert _state(fast) == _state(slow) and fast.completed == 30 * 8
    assert placed[0] == 1  # only the first entry (no action dimension yet) went through _place
