"""A vectorised join of many policy evaluations at once: the bulk path for large teams (a proposal for the monitor).

The monitor's :class:`snd_monitor.core.sampling.SampleAssembler` joins entry by entry in Python (a dict lookup
and insert per (policy, observed agent, step) entry). A team of n robots sends n^2 entries per step, so at n = 64
that is 4096 Python operations per step (bench/bench_scale.py: the assembler is the largest stage at 64).
:func:`dense_join` takes a batch of decoded messages (e.g. the messages one executor wake-up drains) and finds
the observation keys on which every team policy reported with numpy sorts and gathers: O(E log E) C work and
O(messages) Python for E entries.

It implements only the join itself (the sample definition of the paper's d(i,j): every policy on the same
observation): a key is complete when each of the ``team`` policies reported it exactly once in the batch.
Admission rules that depend on history (stale, duplicate across batches, resets, expiry) stay with the
assembler: the entries of incomplete or repeated keys are returned as ``rest`` (indices into the concatenated
entries) for the assembler's per-entry path, so a wired-in version gives the assembler's result when the
assembler holds no pending entry for the completed keys (test/test_scale_join.py checks this equality).

Pure: numpy only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["JoinResult", "dense_join"]


@dataclass
class JoinResult:
    """The complete keys of a batch.

    Attributes:
        observed: [S] observed-agent index (into ``observable``) of each complete sample.
        steps: [S] int64 observation step.
        mean, std: float64 [S, n, A], row i = policy ``team[i]`` (the assembler's Sample layout).
        rest: int64 indices of the entries (in concatenation order) that are not part of a complete key.
    """

    observed: np.ndarray
    steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    rest: np.ndarray


def dense_join(team: Sequence[str], observable: Sequence[str],
               batches: Sequence[tuple[str, Sequence[str], Sequence[int], np.ndarray, np.ndarray]]) -> JoinResult:
    """Join decoded PolicyEvaluation messages into complete samples, vectorised.

    Args:
        team: policy ids (row order of the samples).
        observable: ids of the agents whose observations are joined.
        batches: per message ``(policy_id, observed ids [m], steps [m], mean [m, A], std [m, A])``; every
            message must come from a team policy and have the same A (the caller checks, as the assembler
            does for a whole message).

    Returns:
        A :class:`JoinResult`, samples sorted by (step, observed index).
    """
    n = len(team)
    pol_of = {p: i for i, p in enumerate(team)}
    obs_of = {a: i for i, a in enumerate(observable)}
    n_obs = len(observable)
    if not batches:
        empty = np.zeros(0, np.int64)
        return JoinResult(empty, empty, np.zeros((0, n, 0)), np.zeros((0, n, 0)), empty)
    pol = np.concatenate([np.full(len(b[1]), pol_of[b[0]], np.int64) for b in batches])
    obs = np.concatenate([np.fromiter((obs_of.get(o, -1) for o in b[1]), np.int64, len(b[1])) for b in batches])
    steps = np.concatenate([np.asarray(b[2], np.int64) for b in batches])
    mean = np.concatenate([np.asarray(b[3], np.float64) for b in batches])
    std = np.concatenate([np.asarray(b[4], np.float64) for b in batches])
    total = len(pol)
    known = obs >= 0
    key = np.where(known, steps * max(1, n_obs) + obs, -1)
    # one sort by (key, policy): a key is complete when it has n entries with policies 0..n-1, each once
    order = np.lexsort((pol, key))
    k_sorted, p_sorted = key[order], pol[order]
    starts = np.flatnonzero(np.r_[True, k_sorted[1:] != k_sorted[:-1]])
    counts = np.diff(np.r_[starts, total])
    full = (counts == n) & (k_sorted[starts] >= 0)
    if full.any():
        # exactly policies 0..n-1 in the run (sorted by policy): no repeats, none missing
        idx = starts[full][:, None] + np.arange(n)[None, :]
        full_ok = (p_sorted[idx] == np.arange(n)[None, :]).all(axis=1)
        good_starts = starts[full][full_ok]
    else:
        good_starts = np.zeros(0, np.int64)
    take = order[(good_starts[:, None] + np.arange(n)[None, :]).ravel()] if good_starts.size else \
        np.zeros(0, np.int64)
    in_sample = np.zeros(total, bool)
    in_sample[take] = True
    s = good_starts.size
    a = mean.shape[1]
    out_mean = mean[take].reshape(s, n, a)
    out_std = std[take].reshape(s, n, a)
    first = order[good_starts] if s else np.zeros(0, np.int64)
    return JoinResult(obs[first], steps[first], out_mean, out_std, np.flatnonzero(~in_sample))
