"""monitor: the team's System Neural Diversity, live, from the policy nodes' evaluations.

Subscribes to /<agent>/policy_evaluation (``agents`` or discovered) and joins the entries into samples with
:class:`snd_monitor.core.sampling.SampleAssembler` (a sample = one observation (observed_agent_id, step) on which
every active policy reported; exact key match, no clocks). Complete samples go into a
:class:`snd_monitor.core.diversity.DiversityWindow` holding the last ``window`` observation steps; SND, HSE, the
distance matrix and contributions are read from it (paper Sec. "System Neural Diversity").

Publishes: /snd (snd_msgs/SystemDiversity), /snd/latest (same, TRANSIENT_LOCAL depth 1), /snd/value
(std_msgs/Float64), /snd/distance_matrix (std_msgs/Float64MultiArray, dims labelled with the agent ids) and
/diagnostics (diagnostic_msgs/DiagnosticArray, about 1 Hz).

Hot path: a subscription callback takes its message and up to ``DRAIN_MESSAGES`` more already waiting on any
evaluation topic (one executor round trip for a burst), decodes each (a stream repeating its last layout is
read with numpy gathers, ``cdr.EvaluationLayoutCache``; else ``cdr.decode_policy_evaluation_batch``), feeds the
assembler (``add_many`` per message) and puts the samples completed in the callback into the window with one
``DiversityWindow.add_many`` per run (O(n^2 A) per sample). Reports are computed in a guard-condition callback,
so a burst of samples leads to one report (O(n^2) reads + HSE), not one per sample.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from snd_monitor.nodes.policy_node import AGENT_ID_RE, validate_agent_ids
from snd_monitor.nodes.ros_util import (
    REPORT_DEPTH,
    declare_typed_parameters,
    latched_qos,
    lazy_node_factory,
    publish_diagnostics,
    run_node,
    stream_qos,
)

EVALUATION_TYPE = "snd_msgs/msg/PolicyEvaluation"
#: Without a step-triggered report for this long while new samples arrived, publish anyway (s).
FALLBACK_PUBLISH_S = 0.25
#: A subscription callback also takes up to this many evaluations already waiting (on any topic).
DRAIN_MESSAGES = 64


@dataclass
class AgentState:
    """Per-agent bookkeeping for timeouts and /diagnostics."""

    subscription: object
    last_seen: float
    active: bool = True
    messages: int = 0
    entries: int = 0
    messages_at_diag: int = 0
    entries_at_diag: int = 0
    last_step: int | None = None
    rejections: Counter = field(default_factory=Counter)
    silent_since: float | None = None


def _make_node_class():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.node import Node
    from snd_msgs.msg import PolicyEvaluation, SystemDiversity
    from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension

    from snd_monitor.core import diversity
    from snd_monitor.io.cdr import EvaluationLayoutCache, PolicyEvaluationBatch, decode_policy_evaluation_batch
    from snd_monitor.core.sampling import Rejected, SampleAssembler

    class MonitorNode(Node):
        """Thin shell around SampleAssembler + DiversityWindow (see the module docstring)."""

        def __init__(self, **kwargs):
            super().__init__(kwargs.pop("node_name", "snd_monitor"), **kwargs)
            p = declare_typed_parameters(self, [
                ("agents", [], "string_array", "policy ids; empty = discover */policy_evaluation topics"),
                ("window", 100, "int", "number of most recent observation steps in the window"),
                ("metric", "wasserstein", "string", f"distance: {', '.join(diversity.SYMMETRIC_METRICS)}"),
                ("hse_clustering", "single", "string", f"HSE rule: {', '.join(diversity.HSE_CLUSTERINGS)}"),
                ("publish_every", 1, "int", "publish after this many more complete steps"),
                ("publish_rate", 0.0, "double", "Hz; > 0 publishes on a timer instead of every k steps"),
                ("max_report_rate", 200.0, "double", "Hz; step-triggered reports at most this often (0 = no cap)"),
                ("agent_timeout", 2.0, "double", "s without an evaluation before an agent leaves the team"),
                ("max_pending_steps", 50, "int", "steps an incomplete sample may wait before it expires"),
                ("reset_jump", 5, "int", "a stream stepping back by more than this is a reset"),
                ("action_dim", 0, "int", "team action dimension; 0 = from the first evaluation"),
                ("discovery_period", 1.0, "double", "s; period of topic discovery (agents empty)"),
                ("diagnostics_period", 1.0, "double", "s; period of /diagnostics"),
                ("executor", "single", "string", "single or events (never multi-threaded)"),
            ])
            agents = validate_agent_ids(p["agents"], "agents")
            if p["metric"] not in diversity.SYMMETRIC_METRICS:
                raise ValueError(f"parameter 'metric' must be one of "
                                 f"{', '.join(diversity.SYMMETRIC_METRICS)}, got {p['metric']!r}")
            if p["hse_clustering"] not in diversity.HSE_CLUSTERINGS:
                raise ValueError(f"parameter 'hse_clustering' must be one of "
                                 f"{', '.join(diversity.HSE_CLUSTERINGS)}, got {p['hse_clustering']!r}")
            for name in ("window", "publish_every", "max_pending_steps"):
                if p[name] < 1:
                    raise ValueError(f"parameter {name!r} must be >= 1, got {p[name]}")
            for name in ("reset_jump", "action_dim"):
                if p[name] < 0:
                    raise ValueError(f"parameter {name!r} must be >= 0, got {p[name]}")
            for name in ("agent_timeout", "discovery_period", "diagnostics_period"):
                if not (p[name] > 0 and math.isfinite(p[name])):
                    raise ValueError(f"parameter {name!r} must be > 0 s, got {p[name]}")
            for name in ("publish_rate", "max_report_rate"):
                if not (p[name] >= 0 and math.isfinite(p[name])):
                    raise ValueError(f"parameter {name!r} must be >= 0 Hz, got {p[name]}")
            if p["executor"] not in ("single", "events"):
                raise ValueError(f"parameter 'executor' must be 'single' or 'events', got {p['executor']!r}")
            self.executor_kind = p["executor"]
            self.window_steps = int(p["window"])
            self.metric = p["metric"]
            self.hse_clustering = p["hse_clustering"]
            self.publish_every = int(p["publish_every"])
            self.publish_rate = float(p["publish_rate"])
            self.agent_timeout = float(p["agent_timeout"])
            self.min_report_interval = 1.0 / p["max_report_rate"] if p["max_report_rate"] > 0 else 0.0
            self._deferred = False  # a step-triggered report waits for min_report_interval

            self._layouts = EvaluationLayoutCache()
            self._sample_buffer: list = []  # completed samples of the running callback, not yet in the window
            self.asm = SampleAssembler(max_pending_steps=int(p["max_pending_steps"]),
                                       action_dim=int(p["action_dim"]) or None,
                                       reset_jump=int(p["reset_jump"]), on_reset=self._on_reset)
            self.window = diversity.DiversityWindow(self.metric, max_age_steps=self.window_steps)
            self.agents: dict[str, AgentState] = {}
            self.node_rejections: Counter[str] = Counter()  # rejected before the assembler (whole messages)
            self.window_errors = 0
            self.publishes = 0
            self.last_report: dict | None = None
            self._episode = 0
            self._step_done: Counter[int] = Counter()  # step -> completed samples (trimmed to the window)
            self._observed_seen: dict[str, float] = {}  # observed agent -> last time an entry named it
            self._last_published_step: int | None = None
            self._dirty = False  # samples or team changed since the last report
            self._last_publish_time = time.monotonic()
            self._publish_requested = False

            self.snd_pub = self.create_publisher(SystemDiversity, "/snd", stream_qos(REPORT_DEPTH))
            self.latest_pub = self.create_publisher(SystemDiversity, "/snd/latest", latched_qos())
            self.value_pub = self.create_publisher(Float64, "/snd/value", stream_qos(REPORT_DEPTH))
            self.matrix_pub = self.create_publisher(Float64MultiArray, "/snd/distance_matrix",
                                                    stream_qos(REPORT_DEPTH))
            self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", REPORT_DEPTH)
            self._report_gc = self.create_guard_condition(self._publish_report)
            for agent in agents:
                self._add_agent(agent)
            self.discover = not agents
            if self.discover:
                self.create_timer(float(p["discovery_period"]), self._discover)
                self._discover()
            self._team_active_since: float | None = None  # monotonic time of the first evaluation received
            self.create_timer(min(0.25, self.agent_timeout / 4.0), self._check_timeouts)
            self.create_timer(float(p["diagnostics_period"]), self._publish_diagnostics)
            if self.publish_rate > 0:
                self.create_timer(1.0 / self.publish_rate, self._on_rate_timer)
            self._types = (PolicyEvaluation, SystemDiversity, Float64, Float64MultiArray, MultiArrayDimension,
                           DiagnosticArray, DiagnosticStatus, KeyValue, Rejected)
            self.get_logger().info(
                f"snd monitor: agents {agents or 'discovered'}, window {self.window_steps} steps, metric "
                f"{self.metric}, hse {self.hse_clustering}, "
                + (f"publish at {self.publish_rate} Hz" if self.publish_rate > 0
                   else f"publish every {self.publish_every} steps")
                + f", agent_timeout {self.agent_timeout} s, executor {self.executor_kind}")

        # -- team --------------------------------------------------------------------------------------------

        def _team(self) -> tuple[list[str], list[str]]:
            active = [a for a, s in self.agents.items() if s.active]
            return active, list(self.agents)

        def _apply_team(self) -> None:
            if self._sample_buffer:  # samples completed before the team change go first
                self._flush_samples()
            active, known = self._team()
            self._add_samples(self.asm.set_team(active, observable=known))
            self._dirty = True

        def _add_agent(self, agent: str) -> None:
            from snd_msgs.msg import PolicyEvaluation

            # raw=True: the callback gets the CDR bytes, decoded in one pass by snd_monitor.io.cdr
            sub = self.create_subscription(PolicyEvaluation, f"/{agent}/policy_evaluation",
                                           partial(self._on_evaluation, agent), stream_qos(), raw=True)
            self.agents[agent] = AgentState(sub, time.monotonic())
            self._apply_team()

        def _discover(self) -> None:
            for name, types in self.get_topic_names_and_types():
                if name.endswith("/policy_evaluation") and EVALUATION_TYPE in types:
                    agent = name[1:-len("/policy_evaluation")]
                    if AGENT_ID_RE.match(agent) and agent not in self.agents:
                        self.get_logger().info(f"discovered policy {agent} ({name})")
                        self._add_agent(agent)

        def _check_timeouts(self) -> None:
            now = time.monotonic()
            changed = False
            if self._team_active_since is None:
                return  # no policy has reported yet: the team is not running, so nobody is silent
            for agent, st in self.agents.items():
                # silence counts from the later of the agent's last message and the team's first one, so a
                # monitor started long before its team drops nobody at start-up
                if st.active and now - max(st.last_seen, self._team_active_since) > self.agent_timeout:
                    st.active = False
                    st.silent_since = st.last_seen
                    changed = True
                    if agent in self.window.agent_ids:
                        self.window.remove_agent(agent)
                    silent_s = now - st.last_seen
                    self.get_logger().warning(f"agent {agent} silent for {silent_s:.1f} s (agent_timeout "
                                              f"{self.agent_timeout} s): dropped from the team")
            for observed, seen in list(self._observed_seen.items()):
                if now - seen > self.agent_timeout:
                    del self._observed_seen[observed]
            if changed:
                self._apply_team()
                self._request_report()
            elif (self._dirty and not self._publish_requested and len(self.window)
                  and (self._deferred or now - self._last_publish_time > FALLBACK_PUBLISH_S)):
                self._request_report()

        def _on_reset(self, previous_step: int, new_step: int) -> None:
            self.get_logger().info(f"observation steps jumped back ({previous_step} -> {new_step}): reset, "
                                   "starting a new window")
            if self._sample_buffer:  # the old episode's samples of this callback, as if added one by one
                self._add_samples(self._take_buffer())
            self.window.clear()
            self._step_done.clear()
            self._last_published_step = None
            self._episode = self.asm.episode

        # -- data path ---------------------------------------------------------------------------------------

        def _reject(self, agent: str, reason: str, detail: str) -> None:
            self.agents[agent].rejections[reason] += 1
            self.get_logger().warning(f"rejected evaluation from {agent} ({reason}): {detail}",
                                      throttle_duration_sec=2.0)

        def _on_evaluation(self, agent: str, raw: bytes) -> None:
            """Subscription callback: this message, then up to DRAIN_MESSAGES more that are already waiting on
            any evaluation topic, taken here instead of one executor round trip each (the executor rebuilds
            its wait set per round trip, which costs more than decoding and joining a message). Each stream
            stays in order; the assembler joins any order across streams."""
            self._handle_evaluation(agent, raw)
            budget = DRAIN_MESSAGES
            while budget > 0:
                took = False
                for name, st in list(self.agents.items()):
                    sub = st.subscription
                    try:
                        with sub.handle:
                            taken = sub.handle.take_message(sub.msg_type, True)
                    except Exception:  # noqa: BLE001 - a subscription destroyed meanwhile (InvalidHandle)
                        continue
                    if taken is not None:
                        self._handle_evaluation(name, taken[0])
                        took = True
                        budget -= 1
                if not took:
                    break
            self._flush_samples()

        def _handle_evaluation(self, agent: str, raw: bytes) -> None:
            st = self.agents[agent]
            now = time.monotonic()
            if self._team_active_since is None:
                self._team_active_since = now
            st.last_seen = now
            st.messages += 1
            if not st.active:
                st.active = True
                st.silent_since = None
                self.get_logger().info(f"agent {agent} is back: it rejoins the team")
                self._apply_team()
            batch = self._layouts.lookup(agent, raw)  # same layout as this stream's last message: numpy gathers
            if batch is not None:
                batch = PolicyEvaluationBatch(*batch)
            else:
                try:
                    batch = decode_policy_evaluation_batch(raw)
                except ValueError as err:
                    self.node_rejections["malformed"] += 1
                    self._reject(agent, "malformed", f"undecodable PolicyEvaluation on /{agent}/policy_evaluation: "
                                                     f"{err}")
                    return
                if batch.mean is not None:
                    self._layouts.learn(agent, raw)
            if batch.agent_id != agent:
                self.node_rejections["malformed"] += 1
                self._reject(agent, "malformed", f"message on /{agent}/policy_evaluation says agent_id "
                                                 f"{batch.agent_id!r}")
                return
            asm = self.asm
            st.entries += len(batch.steps)
            if batch.mean is not None:
                samples, rejected = asm.add_many(agent, batch.observed, batch.steps, batch.mean, batch.std)
            else:  # ragged entries: one by one, so each bad one gets its own reason
                samples, rejected = [], []
                for observed, step, (mean, std) in zip(batch.observed, batch.steps, batch.ragged, strict=True):
                    try:
                        samples += asm.add(agent, observed, step, mean, std)
                    except self._types[-1] as err:
                        rejected.append(err)
            for err in rejected:
                self._reject(agent, err.reason, err.detail)
            seen = self._observed_seen
            for observed in set(batch.observed):
                if observed in asm.observable:
                    seen[observed] = now
            if batch.steps:
                newest = max(batch.steps)
                if st.last_step is None or newest > st.last_step or asm.episode != self._episode:
                    st.last_step = newest
            self._sample_buffer += samples  # into the window at the end of the callback (_flush_samples)

        def _take_buffer(self) -> list:
            samples, self._sample_buffer = self._sample_buffer, []
            return samples

        def _flush_samples(self) -> None:
            """Samples completed by the messages of one callback go into the window together (one add_many
            per run), then a report is requested if a step became due."""
            completed = self._add_samples(self._take_buffer()) or self._deferred
            if completed:
                if time.monotonic() - self._last_publish_time >= self.min_report_interval:
                    self._deferred = False
                    self._request_report()
                else:  # reports are capped at max_report_rate: the next message (or the fallback timer) sends it
                    self._deferred = True

        def _add_samples(self, samples) -> bool:
            """Put complete samples into the window, one ``add_many`` per run of samples with the same agents
            and episode (a message completes up to n samples at once); True when one completes a step that is
            due a report. A run the window refuses is retried sample by sample, so only the bad one is lost."""
            due = False
            i = 0
            while i < len(samples):
                first = samples[i]
                j = i + 1
                while (j < len(samples) and samples[j].agent_ids == first.agent_ids
                       and samples[j].episode == first.episode):
                    j += 1
                if j - i == 1:
                    due |= self._add_sample(first)
                    i = j
                    continue
                if first.episode != self._episode:
                    self._on_reset(-1, first.step)
                run = samples[i:j]
                try:
                    self.window.add_many([s.key for s in run], np.stack([s.mean for s in run]),
                                         np.stack([s.std for s in run]), first.agent_ids, [s.step for s in run])
                except ValueError:  # cannot happen for assembler output: find the bad one
                    for s in run:
                        due |= self._add_sample(s)
                else:
                    for s in run:
                        due |= self._count_sample(s)
                i = j
            return due

        def _add_sample(self, sample) -> bool:
            """Put a complete sample into the window; True when it completes a step that is due a report."""
            if sample.episode != self._episode:
                self._on_reset(-1, sample.step)
            try:
                self.window.add(sample.key, sample.mean, sample.std, agent_ids=sample.agent_ids,
                                step=sample.step)
            except ValueError as err:  # cannot happen for assembler output; counted, never fatal
                self.window_errors += 1
                self.get_logger().error(f"window rejected sample {sample.key}: {err}",
                                        throttle_duration_sec=2.0)
                return False
            return self._count_sample(sample)

        def _count_sample(self, sample) -> bool:
            """Bookkeeping for a sample now in the window: completed step counts; True when a report is due."""
            self._dirty = True
            step = sample.step
            self._step_done[step] += 1
            if len(self._step_done) > 4 * self.window_steps + 64:
                cutoff = (self.window.last_step or step) - 2 * self.window_steps
                for s in [s for s in self._step_done if s < cutoff]:
                    del self._step_done[s]
            if self.publish_rate > 0:
                return False
            expected = max(1, len(self._observed_seen))
            if self._step_done[step] < expected:
                return False
            return self._last_published_step is None or step >= self._last_published_step + self.publish_every

        # -- reports -----------------------------------------------------------------------------------------

        def _request_report(self) -> None:
            if not self._publish_requested:
                self._publish_requested = True
                self._report_gc.trigger()

        def _on_rate_timer(self) -> None:
            if self._dirty and len(self.window):
                self._publish_report()

        def _publish_report(self) -> None:
            (_, SystemDiversity, Float64, Float64MultiArray, MultiArrayDimension, *_rest) = self._types
            self._publish_requested = False
            self._deferred = False
            w = self.window
            if not len(w) or not w.agent_ids:
                return
            ids = w.agent_ids
            dist = w.matrix()
            value = diversity.snd(dist)
            hse = diversity.hse(dist, clustering=self.hse_clustering)
            contributions = diversity.agent_contributions(dist)
            stamp = self.get_clock().now().to_msg()
            msg = SystemDiversity()
            msg.header.stamp = stamp
            msg.first_step = int(w.first_step)
            msg.last_step = int(w.last_step)
            msg.snd = float(value)
            msg.hse = float(hse)
            msg.metric = self.metric
            msg.hse_clustering = self.hse_clustering
            msg.agent_ids = list(ids)
            msg.distance_matrix = dist.reshape(-1).tolist()
            msg.contributions = np.asarray(contributions, dtype=np.float64).tolist()
            msg.samples = len(w)
            msg.window_steps = self.window_steps
            self.snd_pub.publish(msg)
            self.latest_pub.publish(msg)
            self.value_pub.publish(Float64(data=float(value)))
            n = len(ids)
            arr = Float64MultiArray()
            label = ",".join(ids)
            arr.layout.dim = [MultiArrayDimension(label=f"agent_i:{label}", size=n, stride=n * n),
                              MultiArrayDimension(label=f"agent_j:{label}", size=n, stride=n)]
            arr.data = msg.distance_matrix
            self.matrix_pub.publish(arr)
            self.publishes += 1
            self._dirty = False
            self._last_publish_time = time.monotonic()
            last = int(w.last_step)
            if self._last_published_step is None or last > self._last_published_step:
                self._last_published_step = last
            self.last_report = {"snd": value, "first_step": msg.first_step, "last_step": msg.last_step,
                                "agent_ids": list(ids), "samples": msg.samples}

        def rejection_counts(self) -> Counter:
            """All rejections by reason (assembler + whole-message rejections in the node)."""
            total = Counter(self.asm.rejections)
            total.update(self.node_rejections)
            return total

        def _publish_diagnostics(self) -> None:
            (*_, _array, DiagnosticStatus, KeyValue, _rejected) = self._types
            now = time.monotonic()
            period = max(1e-3, now - getattr(self, "_last_diag", now - 1.0))
            self._last_diag = now
            statuses = []
            silent = [a for a, s in self.agents.items() if not s.active]
            rejections = self.rejection_counts()
            w = self.window
            expected = max(1, len(self._observed_seen)) * self.window_steps
            main = DiagnosticStatus()
            main.name = "snd_monitor: window"
            main.hardware_id = "snd_monitor"
            if silent:
                main.level = DiagnosticStatus.WARN
                main.message = f"silent agents dropped from the team: {', '.join(silent)}"
            elif not len(w):
                main.level = DiagnosticStatus.WARN
                main.message = "no complete samples yet"
            else:
                main.level = DiagnosticStatus.OK
                snd_text = "" if self.last_report is None else f"SND {self.last_report['snd']:.6g} over "
                main.message = f"{snd_text}{len(w)} samples"
            values = {
                "samples": len(w), "window_steps": self.window_steps,
                "window_fill": f"{min(1.0, len(w) / expected):.3f}",
                "first_step": w.first_step, "last_step": w.last_step,
                "snd": None if self.last_report is None else self.last_report["snd"],
                "team": ",".join(a for a, s in self.agents.items() if s.active),
                "silent": ",".join(silent),
                "complete_samples": self.asm.completed, "expired_samples": self.asm.expired,
                "pending_samples": self.asm.pending, "resets": self.asm.resets, "episode": self.asm.episode,
                "discarded_by_reset": self.asm.discarded_by_reset, "window_errors": self.window_errors,
                "reports": self.publishes, "rejected_total": sum(rejections.values()),
            }
            values.update({f"rejected_{r}": rejections.get(r, 0) for r in
                           ("non_finite", "negative_std", "action_dim_mismatch", "unknown_observed_agent",
                            "unknown_policy", "duplicate", "stale", "malformed")})
            main.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            statuses.append(main)
            for agent, st in self.agents.items():
                s = DiagnosticStatus()
                s.name = f"snd_monitor: agent {agent}"
                s.hardware_id = agent
                age = now - st.last_seen
                if st.active:
                    s.level = DiagnosticStatus.OK
                    s.message = "reporting"
                else:
                    s.level = DiagnosticStatus.WARN
                    s.message = f"silent for {age:.1f} s: dropped from the team"
                vals = {"active": st.active, "age_s": f"{age:.3f}",
                        "rate_hz": f"{(st.messages - st.messages_at_diag) / period:.2f}",
                        "entries_rate_hz": f"{(st.entries - st.entries_at_diag) / period:.2f}",
                        "messages": st.messages, "last_step": st.last_step,
                        "expired_missing": self.asm.expired_missing.get(agent, 0),
                        "rejected": sum(st.rejections.values())}
                vals.update({f"rejected_{k}": v for k, v in sorted(st.rejections.items())})
                st.messages_at_diag = st.messages
                st.entries_at_diag = st.entries
                s.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
                statuses.append(s)
            publish_diagnostics(self, self.diag_pub, statuses)

    return MonitorNode


MonitorNode = lazy_node_factory(_make_node_class, "Build the monitor node (kwargs go to rclpy.node.Node: "
                                 "namespace, parameter_overrides, context, ...).")


def main(argv: list[str] | None = None) -> int:
    return run_node(MonitorNode, argv, executor=None)


if __name__ == "__main__":
    raise SystemExit(main())
