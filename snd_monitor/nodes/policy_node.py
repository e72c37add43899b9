"""policy_node: one robot's policy as a ROS 2 node, evaluated on its own and its teammates' observations.

Topics (relative names resolve in the robot's namespace, e.g. /agent_0/...):
  sub  observation                (snd_msgs/Observation)  own observations: each arrival is one tick
  sub  /<teammate>/observation    (snd_msgs/Observation)  teammates' observations (``team`` or discovered)
  pub  action                     (snd_msgs/Action)       the action for the own observation (same step)
  pub  policy_evaluation          (snd_msgs/PolicyEvaluation)  this policy's Gaussian on every evaluated
                                                           observation, keyed (observed_agent_id, step)
  pub  /diagnostics               (diagnostic_msgs/DiagnosticArray, 1 Hz) ticks, evaluations, rejections

Tick (one batched forward pass): on an own observation the batch is [own obs] + every teammate observation
buffered since the last tick; the action comes from row 0; rows whose step is a multiple of
``evaluate_every`` go into one PolicyEvaluation. If the own stream stops, a ``flush_period`` timer evaluates
buffered teammate observations (again one forward). SND needs every policy on the *same* observations (paper
d(i,j) sums over every agent's observation), hence the teammates' rows.
"""

from __future__ import annotations

import re
import time
from collections import Counter
from functools import partial

import numpy as np

from snd_monitor.nodes.ros_util import (
    REPORT_DEPTH,
    declare_typed_parameters,
    float32_array,
    lazy_node_factory,
    publish_diagnostics,
    run_node,
    stream_qos,
)

AGENT_ID_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")
OBSERVATION_TYPE = "snd_msgs/msg/Observation"


def validate_agent_ids(ids, what: str) -> list[str]:
    """Agent ids become topic names /<id>/...: each must be a valid ROS name (letters, digits, _ and /)."""
    out = []
    for a in ids:
        if not isinstance(a, str) or not AGENT_ID_RE.match(a):
            raise ValueError(f"parameter {what!r}: {a!r} is not a valid agent id (letters, digits, '_', '/'; "
                             "not starting with a digit)")
        out.append(a)
    if len(set(out)) != len(out):
        raise ValueError(f"parameter {what!r}: duplicate agent ids in {out}")
    return out


def _make_node_class():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.node import Node
    from snd_msgs.msg import Action, ActionDistribution, Observation, PolicyEvaluation

    from snd_monitor.core.policy import bad_rows, load_policy

    class PolicyNode(Node):
        """Thin shell around :class:`snd_monitor.core.policy.Policy` (see the module docstring)."""

        def __init__(self, **kwargs):
            super().__init__(kwargs.pop("node_name", "policy_node"), **kwargs)
            p = declare_typed_parameters(self, [
                ("agent_id", "", "string", "this robot's id; empty = last part of the node namespace"),
                ("policy", "", "string", "policy file: TorchScript .pt or weights-only MLP checkpoint"),
                ("arch", "", "string", "architecture YAML/JSON of a checkpoint; empty = next to the policy"),
                ("team", [], "string_array", "teammates' agent ids; empty = discover */observation topics"),
                ("action_mode", "sample", "string", "sample (draw from the Gaussian) or mean"),
                ("evaluate_every", 1, "int", "publish evaluations for observation steps divisible by this"),
                ("seed", 0, "int", "seed of the action sampler"),
                ("obs_dim", 0, "int", "observation length; > 0 checks the policy against it at startup"),
                ("flush_period", 0.05, "double", "s; evaluate buffered teammate observations if no own tick"),
                ("discovery_period", 1.0, "double", "s; period of the teammate topic discovery (team empty)"),
                ("max_batch", 256, "int", "most teammate observations buffered before a forced evaluation"),
                ("executor", "single", "string", "single or events (never multi-threaded)"),
            ])
            ns_last = self.get_namespace().rstrip("/").split("/")[-1]
            agent_id = p["agent_id"] or ns_last
            if not agent_id:
                raise ValueError("parameter 'agent_id' is empty and the node has no namespace to take it "
                                 "from")
            self.agent_id = validate_agent_ids([agent_id], "agent_id")[0]
            if not p["policy"]:
                raise ValueError("parameter 'policy' (path of the policy file) is required")
            if p["action_mode"] not in ("sample", "mean"):
                raise ValueError(f"parameter 'action_mode' must be 'sample' or 'mean', got "
                                 f"{p['action_mode']!r}")
            for name in ("evaluate_every", "max_batch"):
                if p[name] < 1:
                    raise ValueError(f"parameter {name!r} must be >= 1, got {p[name]}")
            for name in ("flush_period", "discovery_period"):
                if not p[name] > 0:
                    raise ValueError(f"parameter {name!r} must be > 0 s, got {p[name]}")
            if p["obs_dim"] < 0:
                raise ValueError(f"parameter 'obs_dim' must be >= 0, got {p['obs_dim']}")
            if p["executor"] not in ("single", "events"):
                raise ValueError(f"parameter 'executor' must be 'single' or 'events', got {p['executor']!r}")
            team = validate_agent_ids(p["team"], "team")
            self.executor_kind = p["executor"]
            self.action_mode = p["action_mode"]
            self.evaluate_every = int(p["evaluate_every"])
            self.flush_period = float(p["flush_period"])
            self.max_batch = int(p["max_batch"])

            import torch

            torch.set_num_threads(1)  # small MLPs, many nodes per machine: no intra-op thread pools
            self.policy = load_policy(p["policy"], p["arch"] or None)
            if p["obs_dim"]:
                self.policy.check_obs_dim(p["obs_dim"])
            self.rng = np.random.default_rng(int(p["seed"]))

            self.rejections: Counter[str] = Counter()
            self.ticks = 0
            self.evaluated = 0
            self.flushes = 0
            self._buffer: list[tuple[str, int, np.ndarray]] = []
            self._buffer_since: float | None = None
            self._subs: dict[str, object] = {}

            self.action_pub = self.create_publisher(Action, "action", stream_qos(REPORT_DEPTH))
            self.eval_pub = self.create_publisher(PolicyEvaluation, "policy_evaluation", stream_qos())
            self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", REPORT_DEPTH)
            self.own_topic = self.resolve_topic_name("observation")
            self.own_sub = self.create_subscription(Observation, "observation", self._on_own, stream_qos())
            for mate in team:
                if mate != self.agent_id:
                    self._subscribe(mate)
            self.discover = not team
            if self.discover:
                self.create_timer(float(p["discovery_period"]), self._discover)
            self.create_timer(self.flush_period, self._on_flush_timer)
            self.create_timer(1.0, self._publish_diagnostics)
            self._msgs = (Action, ActionDistribution, PolicyEvaluation)
            self._diag = (DiagnosticArray, DiagnosticStatus, KeyValue)
            self._bad_rows = bad_rows
            self.get_logger().info(
                f"policy_node {self.agent_id}: {self.policy!r}, own topic {self.own_topic}, teammates "
                f"{sorted(self._subs) if team else 'discovered'}, action_mode {self.action_mode}, "
                f"evaluate_every {self.evaluate_every}")

        # -- topics ------------------------------------------------------------------------------------------

        def _subscribe(self, mate: str) -> None:
            topic = f"/{mate}/observation"
            if mate in self._subs or topic == self.own_topic:
                return
            self._subs[mate] = self.create_subscription(Observation, topic, partial(self._on_teammate, mate),
                                                        stream_qos())

        def _discover(self) -> None:
            for name, types in self.get_topic_names_and_types():
                if name.endswith("/observation") and OBSERVATION_TYPE in types and name != self.own_topic:
                    mate = name[1:-len("/observation")]
                    if AGENT_ID_RE.match(mate) and mate not in self._subs:
                        self.get_logger().info(f"discovered teammate {mate} ({name})")
                        self._subscribe(mate)

        # -- input checks ------------------------------------------------------------------------------------

        def _reject(self, reason: str, detail: str) -> None:
            self.rejections[reason] += 1
            self.get_logger().warning(f"rejected observation ({reason}): {detail}", throttle_duration_sec=2.0)

        def _observation(self, msg, expected_id: str) -> np.ndarray | None:
            if msg.agent_id != expected_id:
                self._reject("agent_id_mismatch", f"message on {expected_id}'s topic says agent_id "
                                                  f"{msg.agent_id!r}")
                return None
            obs = np.frombuffer(msg.data, dtype=np.float32) if len(msg.data) else np.zeros(0, np.float32)
            if self.policy.obs_dim is None:
                try:
                    self.policy.check_obs_dim(obs.size)
                except ValueError as err:
                    self._reject("obs_dim_mismatch", str(err))
                    return None
            if obs.size != self.policy.obs_dim:
                self._reject("obs_dim_mismatch", f"policy {self.policy.name} expects obs_dim "
                                                 f"{self.policy.obs_dim}, observations of {expected_id} have "
                                                 f"{obs.size}")
                return None
            if not np.isfinite(obs).all():
                self._reject("non_finite_observation", f"{expected_id} step {msg.step}")
                return None
            return obs

        # -- callbacks ---------------------------------------------------------------------------------------

        def _on_teammate(self, mate: str, msg) -> None:
            if msg.step % self.evaluate_every:
                return
            obs = self._observation(msg, mate)
            if obs is None:
                return
            if not self._buffer:
                self._buffer_since = time.monotonic()
            self._buffer.append((mate, int(msg.step), obs))
            if len(self._buffer) >= self.max_batch:
                self._evaluate(None)

        def _on_own(self, msg) -> None:
            obs = self._observation(msg, self.agent_id)
            if obs is None:
                return
            self._evaluate((int(msg.step), obs, msg.header))

        def _on_flush_timer(self) -> None:
            if self._buffer and time.monotonic() - self._buffer_since >= self.flush_period:
                self.flushes += 1
                self._evaluate(None)

        def _evaluate(self, own) -> None:
            """One forward pass over [own obs (if any)] + buffered teammate observations; publish."""
            Action, ActionDistribution, PolicyEvaluation = self._msgs
            rows: list[tuple[str, int, np.ndarray]] = []
            if own is not None:
                rows.append((self.agent_id, own[0], own[1]))
            rows += self._buffer
            self._buffer = []
            self._buffer_since = None
            if not rows:
                return
            try:
                mean, std = self.policy(np.stack([r[2] for r in rows]), check=False)
            except ValueError as err:
                self.rejections["policy_error"] += len(rows)
                self.get_logger().error(f"forward pass failed: {err}", throttle_duration_sec=2.0)
                return
            invalid = self._bad_rows(mean, std)
            stamp = self.get_clock().now().to_msg()
            if own is not None:
                self.ticks += 1
                if invalid[0]:
                    self.rejections["invalid_policy_output"] += 1
                    self.get_logger().error(f"policy output on own step {own[0]} is not a valid Gaussian",
                                            throttle_duration_sec=2.0)
                else:
                    action = mean[0] if self.action_mode == "mean" else (
                        mean[0] + std[0] * self.rng.standard_normal(mean.shape[1]))
                    act = Action()
                    act.header.stamp = stamp
                    act.header.frame_id = own[2].frame_id
                    act.agent_id = self.agent_id
                    act.step = own[0]
                    act.data = float32_array(action)
                    self.action_pub.publish(act)
            evaluation = PolicyEvaluation()
            evaluation.header.stamp = stamp
            evaluation.agent_id = self.agent_id
            entries = []
            for i, (observed, step, _obs) in enumerate(rows):
                if step % self.evaluate_every:
                    continue
                if invalid[i]:
                    self.rejections["invalid_policy_output"] += 1
                    continue
                d = ActionDistribution()
                d.observed_agent_id = observed
                d.observation_step = step
                d.mean = float32_array(mean[i])
                d.std = float32_array(std[i])
                entries.append(d)
            if entries:
                evaluation.distributions = entries
                self.eval_pub.publish(evaluation)
                self.evaluated += len(entries)

        def _publish_diagnostics(self) -> None:
            _, DiagnosticStatus, KeyValue = self._diag
            status = DiagnosticStatus()
            status.name = f"policy_node: {self.agent_id}"
            status.hardware_id = self.agent_id
            bad = sum(self.rejections.values())
            status.level = DiagnosticStatus.WARN if bad else DiagnosticStatus.OK
            status.message = f"{self.ticks} ticks, {self.evaluated} evaluations, {bad} rejected"
            values = {"ticks": self.ticks, "evaluations": self.evaluated, "flushes": self.flushes,
                      "teammates": ",".join(sorted(self._subs)), "obs_dim": self.policy.obs_dim,
                      "action_dim": self.policy.action_dim}
            values.update({f"rejected_{k}": v for k, v in sorted(self.rejections.items())})
            status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
            publish_diagnostics(self, self.diag_pub, [status])

    return PolicyNode


PolicyNode = lazy_node_factory(_make_node_class, "Build the policy node (kwargs go to rclpy.node.Node: "
                                 "namespace, parameter_overrides, context, ...).")


def main(argv: list[str] | None = None) -> int:
    return run_node(PolicyNode, argv, executor=None)


if __name__ == "__main__":
    raise SystemExit(main())
