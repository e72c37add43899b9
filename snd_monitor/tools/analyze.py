"""Offline SND analysis of rosbag2 recordings.

``analyze BAG [BAG ...] --out DIR`` (also ``python -m snd_monitor.tools.analyze``).

Data flow (one way, the live monitor's): recorded PolicyEvaluation entries -> ``SampleAssembler`` (the monitor's
exact join on (observed_agent_id, step)) -> complete samples -> ``DiversityWindow`` (the monitor's metric core)
-> SND / HSE / distance matrix / contributions per window -> snd.csv, summary.json, PNG figures.
Central mode (``--policies``): every policy evaluated on every recorded Observation, fed to the same assembler.

Windows (per episode; an episode restarts when the assembler sees a reset): a ``DiversityWindow(metric,
max_age_steps=W)`` is fed the episode's samples in step order; a row is read after the samples with
step <= e have been added, for e = s0, s0 + S, s0 + 2S, ... and the episode's last step (s0 = the episode's
first sample step). This is the monitor's schedule with ``publish_every`` = S and ``window`` = W (it reports when
step s0, s0 + S, ... is complete), so the first rows cover fewer than W steps, as the live /snd does. The
window then holds the samples with step in [e' - W + 1, e'], e' = the newest sample step <= e (the monitor's
eviction rule); ``first_step``/``last_step`` are the smallest/largest sample step in it. A row is skipped when
no sample was added since the previous one (identical content).

Live comparison: every recorded SystemDiversity message is recomputed by ``pipeline.Replay`` from the entries the
monitor's rules accepted (same admission code: agent_id = topic, size, then the assembler): the samples with step
in [first_step, last_step] of its episode that have rows for every one of ``msg.agent_ids``, which is the live
window's content by the monitor's settled-step commit rule (snd_monitor.core.pipeline). The report holds the
largest |live - recomputed| of snd, hse and the matrix over the reports with the same sample count.
No rclpy import anywhere in this module.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from snd_monitor.core.diversity import SYMMETRIC_METRICS, DiversityWindow
from snd_monitor.core.pipeline import (
    SETTINGS,
    DiversityPipeline,
    PipelineConfig,
    Replay,
    agent_of_topic,
    check_setting,
)
from snd_monitor.core.sampling import Rejected, Sample, SampleAssembler
from snd_monitor.io.bag import (
    DECODE_ERRORS,
    OBSERVATION,
    POLICY_EVALUATION,
    SYSTEM_DIVERSITY,
    BagError,
    BagReader,
)
from snd_monitor.io.cdr import CdrError, decode_policy_evaluation, decode_policy_evaluation_columns

#: What decoding one PolicyEvaluation raises: the numpy decoder's CdrError, or rosbags' decode errors.
PE_DECODE_ERRORS: tuple[type[Exception], ...] = (CdrError, *DECODE_ERRORS)

CSV_COLUMNS = ("first_step", "last_step", "snd", "hse", "n_agents", "samples", "bag", "episode", "window_end",
               "t_s", "agent_ids")

# Disturbance topics (README, "Analysing a recording"): exact names or any topic ending in /disturbance or /wind,
# with one of these types. Numeric values are marked where they change; every String message is an event.
DISTURBANCE_NAMES = ("/sim/disturbance", "/wind")
DISTURBANCE_SUFFIXES = ("/disturbance", "/wind")
DISTURBANCE_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32", "std_msgs/msg/Int32", "std_msgs/msg/Int64",
                     "std_msgs/msg/Bool", "std_msgs/msg/String")


def is_disturbance_topic(topic: str, msgtype: str) -> bool:
    """Whether ``topic`` of type ``msgtype`` carries disturbances (e.g. observation noise) to mark on the plots."""
    return msgtype in DISTURBANCE_TYPES and (topic in DISTURBANCE_NAMES or topic.endswith(DISTURBANCE_SUFFIXES))


def natural_key(text: str):
    """Sort key putting agent_2 before agent_10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", text)]


#: analyze's default for ``--stride`` (the pipeline's publish_every): a row every 10 steps, not every step.
DEFAULT_STRIDE = 10
_PIPELINE_DEFAULTS = PipelineConfig()


@dataclass
class Config:
    """Analysis parameters.

    The pipeline's offline settings (snd_monitor.core.pipeline.SETTINGS, the monitor's parameters; ``stride`` is its
    publish_every) and the central-mode policies.
    """

    window: int = _PIPELINE_DEFAULTS.window
    stride: int = DEFAULT_STRIDE
    metric: str = _PIPELINE_DEFAULTS.metric
    hse_clustering: str = _PIPELINE_DEFAULTS.hse_clustering
    max_pending_steps: int = _PIPELINE_DEFAULTS.max_pending_steps
    reset_jump: int = _PIPELINE_DEFAULTS.reset_jump
    max_step_jump: int = _PIPELINE_DEFAULTS.max_step_jump
    action_dim: int = _PIPELINE_DEFAULTS.action_dim
    max_entries: int = _PIPELINE_DEFAULTS.max_entries
    policies: list[tuple[str, str]] = field(default_factory=list)  # (agent id, path) for central mode

    def pipeline_config(self, **changes) -> PipelineConfig:
        """The equivalent PipelineConfig (``changes`` override, e.g. a live report's metric)."""
        values = {s.name: getattr(self, "stride" if s.name == "publish_every" else s.name) for s in SETTINGS
                  if s.offline}
        values.update(changes)
        return PipelineConfig(**values)

    def check(self) -> None:
        """Raise ValueError naming the option when an offline setting is out of its range."""
        for s in SETTINGS:
            if not s.offline:
                continue
            name = "stride" if s.name == "publish_every" else s.name
            reason = check_setting(s, getattr(self, name))
            if reason:
                raise ValueError(f"--{name.replace('_', '-')}: {reason}")


@dataclass
class TimedSample:
    """A complete sample and the bag time (ns) of the entry that completed it."""

    sample: Sample
    t_ns: int


@dataclass
class WindowRow:
    """One report window of a bag: step range, SND, HSE, agent and sample counts, episode."""
    first_step: int
    last_step: int
    snd: float
    hse: float
    n_agents: int
    samples: int
    episode: int
    window_end: int
    t_s: float
    agent_ids: tuple[str, ...]
    matrix: np.ndarray
    contributions: np.ndarray


@dataclass
class BagResult:
    """Everything the analysis found in one bag (pure data; see summary_json for the JSON form)."""

    label: str
    path: str
    storage: str = ""
    mode: str = ""  # 'policy_evaluation' | 'central' | '' (nothing usable)
    error: str = ""  # set when nothing usable was read
    start_ns: int | None = None
    topics: dict = field(default_factory=dict)  # name -> {type, messages, source}
    messages_read: int = 0
    samples: list[TimedSample] = field(default_factory=list)
    rows: list[WindowRow] = field(default_factory=list)
    agent_ids: list[str] = field(default_factory=list)
    matrix: np.ndarray | None = None
    contributions: np.ndarray | None = None
    snd: float = math.nan
    hse: float = math.nan
    counts: dict = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    unknown_topics: dict = field(default_factory=dict)
    live: list[dict] = field(default_factory=list)  # one per recorded SystemDiversity message
    replay: Replay | None = None  # accepted entries for compare_live (None: every entry is in ``samples``)
    live_summary: dict = field(default_factory=dict)
    disturbances: list[dict] = field(default_factory=list)
    episode_offsets: dict = field(default_factory=dict)  # episode -> step offset on the plotting timeline
    time_step: list[tuple[int, float]] = field(default_factory=list)  # (t_ns, timeline step) pairs
    raw_time_step: list[tuple[int, int, int]] = field(default_factory=list)  # (t_ns, episode, step)

    @property
    def usable(self) -> bool:
        """Whether the bag gave samples and no error."""
        return not self.error and bool(self.samples)


# ----------------------------------------------------------------------------------------------------------
# reading a bag into samples


class _Progress:
    """tqdm on stderr for long bags (updates batched; silent for short or unknown-length small bags)."""

    def __init__(self, total: int | None, label: str, enabled: bool):
        self.bar = None
        if enabled and (total is None or total >= 20000):
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, desc=label, unit="msg", file=sys.stderr, mininterval=0.5,
                                dynamic_ncols=True, leave=False)
            except ImportError:  # pragma: no cover - tqdm is in the venv
                self.bar = None
        self.pending = 0

    def tick(self) -> None:
        if self.bar is not None:
            self.pending += 1
            if self.pending >= 2000:
                self.bar.update(self.pending)
                self.pending = 0

    def close(self) -> None:
        if self.bar is not None:
            self.bar.update(self.pending)
            self.bar.close()


def _team_from_topics(topics: Sequence[str]) -> list[str]:
    """Agent ids from /<id>/policy_evaluation topic names (as the monitor names them: agent_of_topic)."""
    ids = [a for a in (agent_of_topic(t) for t in topics) if a]
    return sorted(dict.fromkeys(ids), key=natural_key)


def _load_policies(specs: Sequence[tuple[str, str]]):
    from snd_monitor.core.policy import load_policy

    out = {}
    for agent_id, path in specs:
        if agent_id in out:
            raise ValueError(f"--policies: agent id {agent_id!r} given twice")
        out[agent_id] = load_policy(path)
    return out


def read_bag(path: str | Path, config: Config, label: str | None = None, progress: bool = True,
             policies: dict | None = None) -> BagResult:
    """Read one bag into a BagResult with complete samples, counts, live /snd messages and disturbances.

    ``policies`` {agent_id: Policy} selects central mode. Never raises for a damaged bag: a bag with nothing
    usable comes back with ``error`` set.
    """
    result = BagResult(label=label or Path(path).name, path=str(path))
    try:
        reader = BagReader(path, label=label)
    except BagError as err:
        result.error = str(err)
        return result
    with reader:
        result.label = reader.label
        result.storage = reader.storage
        _ = reader.typestore
        pe_topics = reader.topics_of_type(POLICY_EVALUATION)
        obs_topics = reader.topics_of_type(OBSERVATION)
        snd_topics = reader.topics_of_type(SYSTEM_DIVERSITY)
        dist_topics = [t for t, info in reader.topics.items() if is_disturbance_topic(t, info.msgtype)]
        policies = policies or {}
        central = bool(policies)
        if central and not obs_topics:
            result.error = (f"{path}: --policies given but the bag has no snd_msgs/msg/Observation topic "
                            f"(topics: {sorted(reader.topics)})")
        elif not central and not pe_topics:
            hint = (" It has Observation topics: pass --policies (one policy file per agent, `id=path` or a "
                    "file named after the agent) to evaluate them centrally." if obs_topics else "")
            result.error = (f"{path}: no snd_msgs/msg/PolicyEvaluation topic to analyse (topics: "
                            f"{sorted(reader.topics) or 'none'}).{hint}")
        if result.error:
            result.problems = list(reader.problems)
            result.unknown_topics = dict(reader.unknown_topics)
            return result
        result.mode = "central" if central else "policy_evaluation"
        team = sorted(policies, key=natural_key) if central else _team_from_topics(pe_topics)
        admission = DiversityPipeline(config.pipeline_config(), team)  # the monitor's whole-message rules
        assembler = SampleAssembler(team, max_pending_steps=config.max_pending_steps,
                                    action_dim=config.action_dim or None, reset_jump=config.reset_jump,
                                    max_step_jump=config.max_step_jump)
        replay = result.replay = Replay()
        fast = {t: reader.fast_policy_evaluation(t) for t in pe_topics}
        want = set(snd_topics) | set(dist_topics) | (set(obs_topics) if central else set(pe_topics))
        counts: Counter[str] = Counter()
        malformed: Counter[str] = Counter()
        refused_messages: Counter[str] = Counter()
        per_topic: Counter[str] = Counter()
        observations: list[tuple[int, str, int, np.ndarray]] = []
        last_value: dict[str, Any] = {}
        bar = _Progress(reader.message_count, reader.label, progress)
        samples = result.samples
        time_step = []
        problems: list[tuple[int, str]] = []  # (message number, text): PolicyEvaluations may be decoded later
        # all PolicyEvaluation topics on the fast decoder: gather the payloads, decode them in columns and join
        # them after the loop (_join_deferred); the assembler sees only them, so the order is unchanged
        deferred: list[tuple[int, str, int, bytes]] | None = [] if all(fast.values()) else None

        def feed(topic, policy_id, dists, t_ns):
            """Join one decoded PolicyEvaluation's entries (in bag order) into samples.

            The monitor's whole-message checks come first (agent_id = the topic's agent, size).
            """
            counts["policy_evaluations"] += 1
            dists = list(dists)
            refused = admission.admit(agent_of_topic(topic), policy_id, len(dists))
            if refused is not None:
                assembler.rejections[refused[0]] += max(1, len(dists))
                counts["distributions"] += len(dists)
                if refused_messages[refused[0]] < 3:
                    problems.append((counts["policy_evaluations"], f"{topic}: {refused[0]}: {refused[1]}"))
                refused_messages[refused[0]] += 1
                return
            for observed, step, mean, std in dists:
                counts["distributions"] += 1
                try:
                    done = assembler.add(policy_id, observed, step, mean, std)
                except Rejected:
                    continue
                replay.add(assembler.episode, policy_id, observed, step, mean, std)
                if done:
                    for s in done:
                        samples.append(TimedSample(s, t_ns))
                    time_step.append((t_ns, s.episode, s.step))

        def undecodable(number, topic, t_ns, err):
            malformed[topic] += 1
            if malformed[topic] <= 3:
                problems.append((number, f"{topic}: undecodable message at t={t_ns} ns "
                                         f"({type(err).__name__}: {err}); skipped"))

        try:
            for number, (topic, t_ns, raw) in enumerate(reader.messages(sorted(want))):
                bar.tick()
                per_topic[topic] += 1
                if result.start_ns is None or t_ns < result.start_ns:
                    result.start_ns = t_ns
                msgtype = reader.topics[topic].msgtype
                if msgtype == POLICY_EVALUATION:
                    if deferred is not None:
                        deferred.append((number, topic, t_ns, raw))
                        continue
                    try:
                        if fast[topic]:
                            policy_id, dists = decode_policy_evaluation(raw)
                        else:
                            msg = reader.deserialize(raw, msgtype)
                            policy_id = msg.agent_id
                            dists = [(d.observed_agent_id, int(d.observation_step), d.mean, d.std)
                                     for d in msg.distributions]
                    except PE_DECODE_ERRORS as err:
                        undecodable(number, topic, t_ns, err)
                        continue
                    feed(topic, policy_id, dists, t_ns)
                elif msgtype == OBSERVATION:
                    try:
                        msg = reader.deserialize(raw, msgtype)
                        data = np.asarray(msg.data, dtype=np.float32)
                        observations.append((t_ns, str(msg.agent_id), int(msg.step), data))
                    except DECODE_ERRORS as err:
                        malformed[topic] += 1
                        if malformed[topic] <= 3:
                            problems.append((number, f"{topic}: undecodable Observation at t={t_ns} ns ({err})"))
                elif msgtype == SYSTEM_DIVERSITY:
                    try:
                        msg = reader.deserialize(raw, msgtype)
                        result.live.append(_live_dict(topic, t_ns, msg))
                    except DECODE_ERRORS as err:
                        malformed[topic] += 1
                        problems.append((number, f"{topic}: undecodable SystemDiversity at t={t_ns} ns "
                                                 f"({err})"))
                else:
                    try:
                        msg = reader.deserialize(raw, msgtype)
                    except DECODE_ERRORS:
                        malformed[topic] += 1
                        continue
                    value = msg.data
                    if msgtype != "std_msgs/msg/String":
                        value = float(value)
                        if topic in last_value and (last_value[topic] == value
                                                    or (math.isnan(value) and math.isnan(last_value[topic]))):
                            continue
                    last_value[topic] = value
                    result.disturbances.append({"topic": topic, "t_ns": int(t_ns), "value": value})
        finally:
            bar.close()
        if deferred:
            if _join_deferred(deferred, assembler, feed, undecodable, counts, samples, time_step,
                              config.max_entries):
                result.replay = None  # clean: every entry is in a sample; compare_live replays the samples
        result.problems.extend(text for _number, text in sorted(problems, key=lambda item: item[0]))
        if central:
            samples.extend(_central_samples(assembler, policies, observations, counts, result.problems))
            time_step = [(ts.t_ns, ts.sample.episode, ts.sample.step) for ts in samples]
        assembler.expire()
        result.problems.extend(reader.problems)
        result.unknown_topics = dict(reader.unknown_topics)
        result.messages_read = reader.messages_read
        result.topics = {name: {"type": info.msgtype, "messages": per_topic.get(name, 0),
                                "recorded": info.count, "definition": info.type_source or "unknown"}
                         for name, info in sorted(reader.topics.items())}
        result.counts = {
            "policy_evaluations": counts["policy_evaluations"],
            "distributions": counts["distributions"],
            "observations": len(observations),
            "central_evaluations": counts["central_evaluations"],
            "samples": len(samples),
            "rejected": {reason: n for reason, n in sorted(assembler.rejections.items()) if n},
            "incomplete_expired": assembler.expired,
            "incomplete_missing_policy": dict(sorted(assembler.expired_missing.items())),
            "incomplete_pending_at_end": assembler.pending,
            "discarded_by_reset": assembler.discarded_by_reset,
            "resets": assembler.resets,
            "malformed_messages": dict(sorted(malformed.items())),
            "refused_messages": dict(sorted(refused_messages.items())),
            "team": list(assembler.team),
        }
        result.raw_time_step = time_step
    if not result.samples and result.messages_read == 0:
        result.error = (f"{path}: 0 messages could be read (topics: {sorted(result.topics) or 'none'}"
                        f"{'; ' + result.problems[0] if result.problems else ''})")
    elif not result.samples:
        c = result.counts
        result.error = (f"{path}: no complete sample (every policy of the team {c['team']} on one "
                        f"observation) could be assembled; rejected: {c['rejected'] or 'none'}, "
                        f"incomplete: {c['incomplete_expired'] + c['incomplete_pending_at_end']}")
    return result


def _join_deferred(deferred, assembler: SampleAssembler, feed, undecodable, counts: Counter, samples: list,
                   time_step: list, max_entries: int) -> bool:
    """Decode the gathered PolicyEvaluation payloads in columns and join them, exactly as the per-entry path.

    ``deferred``: (message number, topic, t_ns, raw) in bag order. When every decodable message comes from a
    team policy and :meth:`SampleAssembler.add_clean` accepts the whole stream as clean, the samples come from
    its vectorised join (proven and tested equal to ``add`` entry by entry); otherwise, or when the payloads do
    not decode to one action dimension, every message goes through ``feed`` (the per-entry path) in bag order.
    Undecodable messages are reported through ``undecodable`` either way. Returns True when the vectorised join
    took the whole stream.
    """
    columns = decode_policy_evaluation_columns([raw for _n, _topic, _t, raw in deferred])
    if columns is None:  # mixed action dimensions: message by message, the original way
        for number, topic, t_ns, raw in deferred:
            try:
                policy_id, dists = decode_policy_evaluation(raw)
            except CdrError as err:
                undecodable(number, topic, t_ns, err)
                continue
            feed(topic, policy_id, dists, t_ns)
        return False
    for i, error in sorted(columns.errors.items()):
        number, topic, t_ns, _raw = deferred[i]
        undecodable(number, topic, t_ns, error)
    decoded = [i for i, a in enumerate(columns.agent_ids) if a is not None]
    offsets = columns.offsets
    policy_ids = sorted({columns.agent_ids[i] for i in decoded})
    admitted = all(columns.agent_ids[i] == agent_of_topic(deferred[i][1]) for i in decoded)
    if decoded and admitted and set(policy_ids) <= set(assembler.team) \
            and int(np.diff(offsets).max(initial=0)) <= max_entries:
        per_message = np.zeros(len(deferred), dtype=np.int64)
        position = {p: k for k, p in enumerate(policy_ids)}
        per_message[decoded] = [position[columns.agent_ids[i]] for i in decoded]
        policy_index = np.repeat(per_message, np.diff(offsets))
        joined = assembler.add_clean(policy_ids, columns.names, policy_index, columns.observed_index,
                                     columns.steps, columns.mean, columns.std)
        if joined is not None:
            completes, done = joined
            counts["policy_evaluations"] += len(decoded)
            counts["distributions"] += int(offsets[-1])
            message_of = np.searchsorted(offsets, completes, side="right") - 1
            for s, i in zip(done, message_of.tolist(), strict=True):
                t_ns = deferred[i][2]
                samples.append(TimedSample(s, t_ns))
                time_step.append((t_ns, s.episode, s.step))
            return True
    names = columns.names
    for i in decoded:
        lo, hi = int(offsets[i]), int(offsets[i + 1])
        observed = [names[k] for k in columns.observed_index[lo:hi].tolist()]
        entries = zip(observed, columns.steps[lo:hi].tolist(), columns.mean[lo:hi], columns.std[lo:hi], strict=True)
        feed(deferred[i][1], columns.agent_ids[i], entries, deferred[i][2])
    return False


def _live_dict(topic: str, t_ns: int, msg) -> dict:
    ids = [str(a) for a in msg.agent_ids]
    n = len(ids)
    dm = np.asarray(msg.distance_matrix, dtype=np.float64)
    return {"topic": topic, "t_ns": int(t_ns), "first_step": int(msg.first_step), "last_step": int(msg.last_step),
            "snd": float(msg.snd), "hse": float(msg.hse), "metric": str(msg.metric) or "wasserstein",
            "hse_clustering": str(msg.hse_clustering) or "single", "agent_ids": ids,
            "matrix": dm.reshape(n, n) if dm.size == n * n else None, "samples": int(msg.samples),
            "window_steps": int(msg.window_steps)}


def _central_samples(assembler: SampleAssembler, policies: dict, observations, counts: Counter,
                     problems: list[str]) -> list[TimedSample]:
    """Evaluate every policy on every recorded observation and feed the entries to the assembler in bag order.

    One batched pass per policy and observation size.
    """
    out: list[TimedSample] = []
    if not observations:
        return out
    by_dim: dict[int, list[int]] = defaultdict(list)
    for i, (_t, _a, _s, data) in enumerate(observations):
        by_dim[data.size].append(i)
    outputs: dict[str, dict[int, tuple[np.ndarray, np.ndarray]]] = {p: {} for p in policies}
    for dim, idx in by_dim.items():
        batch = np.stack([observations[i][3] for i in idx])
        for pid, policy in policies.items():
            try:
                policy.check_obs_dim(dim)
                for lo in range(0, len(idx), 4096):
                    mean, std = policy(batch[lo:lo + 4096])
                    for k, i in enumerate(idx[lo:lo + 4096]):
                        outputs[pid][i] = (mean[k], std[k])
            except ValueError as err:
                problems.append(f"policy {pid}: cannot evaluate the {len(idx)} observations of size {dim} ({err})")
    order = sorted(range(len(observations)), key=lambda i: observations[i][0])
    for i in order:
        t_ns, observed, step, _data = observations[i]
        for pid in assembler.team:
            got = outputs.get(pid, {}).get(i)
            if got is None:
                continue
            counts["central_evaluations"] += 1
            try:
                done = assembler.add(pid, observed, step, got[0], got[1])
            except Rejected:
                continue
            out.extend(TimedSample(s, t_ns) for s in done)
    return out


# ----------------------------------------------------------------------------------------------------------
# windows (pure)


def _window_values(window: DiversityWindow, clustering: str, order: Sequence[str] | None = None):
    """(agent_ids, matrix, snd, hse, contributions) of the agents that have data in the window."""
    from snd_monitor.core.diversity import agent_contributions, hse, snd

    ids = window.agent_ids
    matrix = window.matrix()
    counts = window.pair_counts()
    keep = [i for i in range(len(ids)) if len(ids) == 1 or counts[i].sum() > 0]
    if order is not None:
        pos = {a: i for i, a in enumerate(ids)}
        keep = [pos[a] for a in order if a in pos and pos[a] in keep]
    sub = matrix[np.ix_(keep, keep)]
    names = tuple(ids[i] for i in keep)
    if len(keep) < 2:
        return names, sub, math.nan, math.nan, np.full(len(keep), math.nan)
    return names, sub, snd(sub), hse(sub, clustering=clustering), agent_contributions(sub)


def _episodes(samples: Sequence[TimedSample]) -> dict[int, list[TimedSample]]:
    out: dict[int, list[TimedSample]] = defaultdict(list)
    for ts in samples:
        out[ts.sample.episode].append(ts)
    for ep in out:
        out[ep].sort(key=lambda ts: ts.sample.step)  # stable: arrival order within a step
    return dict(sorted(out.items()))


def _add_chunk(window: DiversityWindow, items: Sequence[TimedSample], lo: int, hi: int) -> None:
    """``window.add`` of items[lo:hi] in order, as one ``add_many`` per run of samples with the same agents."""
    while lo < hi:
        ids = items[lo].sample.agent_ids
        run = lo + 1
        while run < hi and items[run].sample.agent_ids == ids:
            run += 1
        chunk = [ts.sample for ts in items[lo:run]]
        window.add_many([s.key for s in chunk], np.stack([s.mean for s in chunk]), np.stack([s.std for s in chunk]),
                        ids, [s.step for s in chunk])
        lo = run


def compute_windows(samples: Sequence[TimedSample], config: Config, start_ns: int | None = None) -> list[WindowRow]:
    """Sliding windows of ``config.window`` steps every ``config.stride`` steps (module docstring)."""
    rows: list[WindowRow] = []
    t0 = start_ns or 0
    for episode, items in _episodes(samples).items():
        window = DiversityWindow(config.metric, max_age_steps=config.window)
        s0, s_last = items[0].sample.step, items[-1].sample.step
        ends = list(range(s0, s_last + 1, config.stride))
        if ends[-1] < s_last:
            ends.append(s_last)
        item_steps = np.fromiter((ts.sample.step for ts in items), dtype=np.int64, count=len(items))
        stops = np.searchsorted(item_steps, ends, side="right").tolist()  # items are sorted by step
        i = 0
        for end, stop in zip(ends, stops, strict=True):
            if stop == i:
                continue
            _add_chunk(window, items, i, stop)
            last_t = items[stop - 1].t_ns
            i = stop
            first, last = window.first_step, window.last_step  # None only when the window is empty
            if first is None or last is None:
                continue
            names, matrix, snd_v, hse_v, contrib = _window_values(window, config.hse_clustering)
            rows.append(WindowRow(first_step=int(first), last_step=int(last), snd=snd_v,
                                  hse=hse_v, n_agents=len(names), samples=len(window), episode=episode,
                                  window_end=int(end), t_s=(last_t - t0) / 1e9, agent_ids=names, matrix=matrix,
                                  contributions=contrib))
    return rows


def whole_bag(samples: Sequence[TimedSample], config: Config):
    """(agent_ids, matrix, snd, hse, contributions) over every sample of the bag.

    When every sample has the same agents (the usual case) the matrix is ``behavioral_distance_matrix`` over
    the stacked samples (one vectorised pass; the same kernel and mean as the window); otherwise a
    ``DiversityWindow`` without eviction averages each pair over the samples that contain it.
    """
    from snd_monitor.core.diversity import agent_contributions, behavioral_distance_matrix, hse, snd

    sets = {ts.sample.agent_ids for ts in samples}
    if len(sets) == 1:
        ids = next(iter(sets))
        matrix = behavioral_distance_matrix(np.stack([ts.sample.mean for ts in samples]),
                                            np.stack([ts.sample.std for ts in samples]), metric=config.metric)
        if len(ids) < 2:
            return ids, matrix, math.nan, math.nan, np.full(len(ids), math.nan)
        return ids, matrix, snd(matrix), hse(matrix, clustering=config.hse_clustering), agent_contributions(matrix)
    window = DiversityWindow(config.metric)
    for ts in samples:
        s = ts.sample
        window.add((s.episode, *s.key), s.mean, s.std, s.agent_ids, s.step)
    return _window_values(window, config.hse_clustering)


def compare_live(result: BagResult, config: Config) -> dict:
    """Recompute every recorded SystemDiversity report and fill ``result.live[*]['recomputed']``; returns the summary.

    A live report is the monitor's window, whose content is every complete sample with step in
    [first_step, last_step] over exactly ``agent_ids`` (the settled-step commit rule of
    snd_monitor.core.pipeline): :class:`~snd_monitor.core.pipeline.Replay` rebuilds it from the recorded entries
    the monitor's rules accepted. The report's episode is the latest one that started before it. ``compared``
    counts the reports with the same sample count (sample_set "all"); ``sample_count_mismatches`` the others
    (entries the recorder and the monitor did not both receive, or a stream out of step order; the monitor's
    /diagnostics ``late_samples`` counts the latter).
    """
    if not result.live:
        return {}
    replay = result.replay
    if replay is None:
        replay = Replay()
        for ts in result.samples:
            replay.add_sample(ts.sample)
    episodes = _episodes(result.samples)
    starts = {ep: min(ts.t_ns for ts in items) for ep, items in episodes.items()}
    cache: dict[tuple, dict] = {}
    worst = {"snd": 0.0, "hse": 0.0, "matrix": 0.0}
    compared = mismatched = unmatched = 0
    for live in result.live:
        candidates = [ep for ep, t in starts.items() if t <= live["t_ns"]] or list(episodes)[:1]
        if not candidates:
            unmatched += 1
            live["recomputed"] = None
            continue
        ep = candidates[-1]
        live["episode"] = ep
        metric = live["metric"] if live["metric"] in SYMMETRIC_METRICS else config.metric
        key = (ep, live["first_step"], live["last_step"], tuple(live["agent_ids"]), metric, live["hse_clustering"])
        rec = cache.get(key)
        if rec is None:
            rep = replay.recompute(ep, live["first_step"], live["last_step"], live["agent_ids"],
                                   config.pipeline_config(metric=metric, hse_clustering=live["hse_clustering"]))
            rec = {"samples": 0, "snd": math.nan, "hse": math.nan, "agent_ids": [], "matrix": None} if rep is None \
                else {"samples": rep.samples, "snd": rep.snd, "hse": rep.hse, "agent_ids": list(rep.agent_ids),
                      "matrix": rep.matrix}
            cache[key] = rec
        rec = dict(rec, sample_set="all" if rec["samples"] == live["samples"] else "mismatch")
        live["recomputed"] = rec
        if rec["samples"] == 0 or not math.isfinite(rec["snd"]):
            unmatched += 1
            continue
        if rec["samples"] != live["samples"]:
            mismatched += 1
            continue
        compared += 1
        worst["snd"] = max(worst["snd"], abs(rec["snd"] - live["snd"]))
        if math.isfinite(live["hse"]) and math.isfinite(rec["hse"]):
            worst["hse"] = max(worst["hse"], abs(rec["hse"] - live["hse"]))
        if live["matrix"] is not None and rec["agent_ids"] == live["agent_ids"]:
            worst["matrix"] = max(worst["matrix"], float(np.nanmax(np.abs(rec["matrix"] - live["matrix"]))))
    return {"messages": len(result.live), "compared": compared, "sample_count_mismatches": mismatched,
            "not_recomputable": unmatched, "max_abs_diff_snd": worst["snd"], "max_abs_diff_hse": worst["hse"],
            "max_abs_diff_matrix": worst["matrix"]}


def finish(result: BagResult, config: Config) -> BagResult:
    """Windows, whole-bag values, the plotting timeline, disturbance steps and the live comparison."""
    if not result.usable:
        return result
    result.rows = compute_windows(result.samples, config, result.start_ns)
    names, matrix, snd_v, hse_v, contrib = whole_bag(result.samples, config)
    result.agent_ids, result.matrix, result.snd, result.hse, result.contributions = (
        list(names), matrix, snd_v, hse_v, contrib)
    # timeline: episodes placed one after the other on the step axis
    offset = 0
    for ep, items in _episodes(result.samples).items():
        result.episode_offsets[ep] = offset - items[0].sample.step if ep else 0
        offset = items[-1].sample.step + result.episode_offsets[ep] + 1
    raw = sorted(result.raw_time_step)
    result.time_step = [(t, step + result.episode_offsets.get(ep, 0)) for t, ep, step in raw]
    if result.time_step:
        ts = np.array([t for t, _ in result.time_step], dtype=np.float64)
        st = np.maximum.accumulate(np.array([s for _, s in result.time_step], dtype=np.float64))
        for d in result.disturbances:
            d["step"] = float(np.interp(d["t_ns"], ts, st))
    result.live_summary = compare_live(result, config)
    return result


def analyze_bags(paths: Sequence[str | Path], config: Config, progress: bool = True) -> list[BagResult]:
    """Read and analyse each bag (labels made unique); pure apart from reading files."""
    config.check()
    policies = _load_policies(config.policies) if config.policies else None
    results = []
    labels: Counter[str] = Counter()
    for path in paths:
        p = Path(path)
        label = (p.stem if p.is_file() else p.name) or str(p)
        labels[label] += 1
        if labels[label] > 1:
            label = f"{label}#{labels[label]}"
        results.append(finish(read_bag(p, config, label=label, progress=progress, policies=policies), config))
    return results


# ----------------------------------------------------------------------------------------------------------
# outputs


def _num(value: float) -> str:
    return repr(float(value)) if math.isfinite(value) else ("nan" if math.isnan(value) else str(value))


def write_csv(results: Sequence[BagResult], path: Path) -> None:
    """One row per window, CSV_COLUMNS (floats with repr precision, so values round-trip exactly)."""
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(CSV_COLUMNS)
        for r in results:
            for w in r.rows:
                writer.writerow([w.first_step, w.last_step, _num(w.snd), _num(w.hse), w.n_agents, w.samples,
                                 r.label, w.episode, w.window_end, f"{w.t_s:.6f}", " ".join(w.agent_ids)])


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


LIVE_COLUMNS = ("bag", "topic", "t_s", "first_step", "last_step", "live_snd", "recomputed_snd", "abs_diff_snd",
                "live_hse", "recomputed_hse", "live_samples", "recomputed_samples", "sample_set")


def write_live_csv(results: Sequence[BagResult], path: Path) -> bool:
    """live_vs_recomputed.csv: one row per recorded SystemDiversity message (False if there is none)."""
    rows = [(r, live) for r in results for live in r.live]
    if not rows:
        return False
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(LIVE_COLUMNS)
        for r, live in rows:
            rec = live.get("recomputed") or {"snd": math.nan, "hse": math.nan, "samples": 0, "sample_set": "none"}
            t0 = r.start_ns or 0
            writer.writerow([r.label, live["topic"], f"{(live['t_ns'] - t0) / 1e9:.6f}", live["first_step"],
                             live["last_step"], _num(live["snd"]), _num(rec["snd"]),
                             _num(abs(live["snd"] - rec["snd"])), _num(live["hse"]), _num(rec["hse"]),
                             live["samples"], rec["samples"], rec.get("sample_set", "")])
    return True


def summary_json(results: Sequence[BagResult], config: Config, figures: Sequence[str]) -> dict:
    """The summary.json content: per bag its windows, matrix, counts and live comparison; the config; figures."""
    bags = []
    for r in results:
        rows = r.rows
        snds = np.array([w.snd for w in rows if math.isfinite(w.snd)])
        bags.append({
            "label": r.label, "path": r.path, "storage": r.storage, "mode": r.mode, "usable": r.usable,
            "error": r.error or None, "agent_ids": r.agent_ids, "distance_matrix": r.matrix,
            "contributions": r.contributions, "snd": r.snd, "hse": r.hse, "samples": len(r.samples),
            "windows": len(rows),
            "snd_windows": ({"mean": snds.mean(), "min": snds.min(), "max": snds.max()} if snds.size else None),
            "counts": r.counts, "messages_read": r.messages_read, "topics": r.topics,
            "unknown_topics": r.unknown_topics, "problems": r.problems, "live_comparison": r.live_summary or None,
            "disturbances": r.disturbances,
        })
    return _jsonable({"config": {"window": config.window, "stride": config.stride, "metric": config.metric,
                                 "hse_clustering": config.hse_clustering,
                                 "max_pending_steps": config.max_pending_steps, "reset_jump": config.reset_jump,
                                 "max_step_jump": config.max_step_jump, "action_dim": config.action_dim,
                                 "max_entries": config.max_entries,
                                 "policies": [f"{a}={p}" for a, p in config.policies]},
                      "csv": "snd.csv", "figures": list(figures), "bags": bags})


def summary_table(results: Sequence[BagResult]) -> str:
    """One-screen plain-text table of the run."""
    head = f"{'bag':<24} {'mode':<8} {'agents':>6} {'samples':>8} {'windows':>7} {'SND':>9} {'SND min..max':>19} " \
           f"{'rejected':>8} {'incompl':>7} {'live max|d|':>11}"
    lines = [head, "-" * len(head)]
    for r in results:
        if not r.usable:
            lines.append(f"{r.label[:24]:<24} {'-':<8} {'NOT USABLE: ' + (r.error or '')[:90]}")
            continue
        snds = [w.snd for w in r.rows if math.isfinite(w.snd)]
        rng = f"{min(snds):.4g}..{max(snds):.4g}" if snds else "-"
        rejected = sum(r.counts.get("rejected", {}).values()) + sum(r.counts.get("malformed_messages", {}).values())
        incomplete = r.counts.get("incomplete_expired", 0) + r.counts.get("incomplete_pending_at_end", 0)
        live = r.live_summary.get("max_abs_diff_snd") if r.live_summary else None
        live_s = f"{live:.2e}" if live is not None else "-"
        mode = "central" if r.mode == "central" else "pe"
        lines.append(f"{r.label[:24]:<24} {mode:<8} {len(r.agent_ids):>6} {len(r.samples):>8} {len(r.rows):>7} "
                     f"{r.snd:>9.4g} {rng:>19} {rejected:>8} {incomplete:>7} {live_s:>11}")
        for p in r.problems[:3]:
            lines.append(f"  ! {p[:140]}")
        if len(r.problems) > 3:
            lines.append(f"  ! ... {len(r.problems) - 3} more in summary.json")
        if r.unknown_topics:
            lines.append(f"  skipped topics of unknown type: {', '.join(sorted(r.unknown_topics))[:140]}")
    return "\n".join(lines)


def write_outputs(results: Sequence[BagResult], config: Config, out: Path) -> dict:
    """snd.csv, summary.json and the figures in ``out``; returns the summary dict."""
    from snd_monitor.tools import plots

    out.mkdir(parents=True, exist_ok=True)
    usable = [r for r in results if r.usable]
    write_csv(usable, out / "snd.csv")
    write_live_csv(usable, out / "live_vs_recomputed.csv")
    figures = plots.write_figures(usable, out) if usable else []
    summary = summary_json(results, config, [str(Path(f).name) for f in figures])
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    return summary


def parse_policy_spec(spec: str) -> tuple[str, str]:
    """'id=path' or 'path' (agent id = file stem)."""
    if "=" in spec and not Path(spec).exists():
        agent_id, path = spec.split("=", 1)
        if not agent_id or not path:
            raise ValueError(f"--policies entry {spec!r}: expected id=path or a file path")
        return agent_id, path
    return Path(spec).stem, spec


def build_parser() -> argparse.ArgumentParser:
    """The ``analyze`` command line, its window options generated from the pipeline's settings."""
    p = argparse.ArgumentParser(
        prog="analyze", description="SND / HSE / behavioural distance matrices from rosbag2 recordings "
        "(rosbag2 directories with sqlite3 or mcap storage, or bare .mcap files).")
    p.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 directory or .mcap/.db3 file; several "
                   "bags are overlaid on one timeline")
    p.add_argument("--out", "-o", required=True, type=Path, metavar="DIR", help="output directory")
    short = {"window": ["-w"], "metric": ["-m"], "publish_every": ["-s", "--publish-every"]}
    for setting in SETTINGS:  # the monitor's pipeline parameters, same defaults, ranges and choices
        if not setting.offline:
            continue
        name = "stride" if setting.name == "publish_every" else setting.name
        default = DEFAULT_STRIDE if name == "stride" else setting.default
        kind = {"int": int, "double": float, "string": str}[setting.type]
        extra = f" in [{setting.range[0]:g}, {setting.range[1]:g}]" if setting.range else ""
        p.add_argument(f"--{name.replace('_', '-')}", *short.get(setting.name, []), dest=name, type=kind,
                       default=default, choices=setting.choices, metavar=None if setting.choices else name.upper(),
                       help=f"{setting.description} (monitor parameter {setting.name}{extra}; default {default})")
    p.add_argument("--policies", nargs="+", default=[], metavar="FILE", help="central mode: one policy per "
                   "agent (id=path or a file named after the agent), evaluated on the recorded Observations")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``analyze``: returns 0, 1 when no bag was usable, 2 on bad options."""
    args = build_parser().parse_args(argv)
    try:
        config = Config(**{("stride" if s.name == "publish_every" else s.name):
                           getattr(args, "stride" if s.name == "publish_every" else s.name)
                           for s in SETTINGS if s.offline},
                        policies=[parse_policy_spec(s) for s in args.policies])
        config.check()
    except ValueError as err:
        print(f"analyze: error: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        results = analyze_bags(args.bags, config, progress=not args.no_progress)
    except ValueError as err:  # policy files, configuration
        print(f"analyze: error: {err}", file=sys.stderr)
        return 2
    summary = write_outputs(results, config, args.out)
    print(summary_table(results))
    for r in results:
        if not r.usable:
            print(f"analyze: {r.label}: {r.error}", file=sys.stderr)
    print(f"wrote {args.out / 'snd.csv'}, {args.out / 'summary.json'}, "
          f"{', '.join(summary['figures']) or 'no figures'} in {time.perf_counter() - t0:.1f} s")
    return 0 if all(r.usable for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
