"""`sim_bridge` node: one pymunk scenario stands in for a robot team on the ROS graph.

Per robot ``agent_<i>`` it publishes ``/<agent_id>/observation`` (snd_msgs/Observation, ``step`` = team control
step) and subscribes ``/<agent_id>/action`` (snd_msgs/Action). Team-wide topics:

- ``/sim/reward``       std_msgs/Float64MultiArray, per-agent reward of the last step (layout label = agent ids)
- ``/sim/episode``      std_msgs/UInt32, episode index, published (latched) at every reset
- ``/sim/disturbance``  std_msgs/Float64, current disturbance value (wind m/s^2, or navigation goal_spread),
                        latched, published when it changes
- ``/sim/events``       std_msgs/String, one line per event ("step=300 wind=2.0", "step=512 reset episode=3")
- ``/sim/markers``      visualization_msgs/MarkerArray of the scene (RViz / Foxglove), at most 10 Hz
- ``/clock``            rosgraph_msgs/Clock, sim time = step * dt (lockstep mode only)
- ``/diagnostics``      diagnostic_msgs/DiagnosticArray at 1 Hz: steps/s, rejected actions, action timeouts

Modes: ``lockstep`` publishes step t's observations, waits for every agent's action for step t (or
``action_timeout`` s, after which the missing agents' last valid actions are held and the timeout is counted),
then steps the physics; ``rate`` > 0 caps the step rate (Hz). ``realtime`` steps at ``rate`` Hz with whatever
actions arrived (zero-order hold). The step counter is monotonic across episodes (an episode reset is announced on
/sim/episode, not by rewinding ``step``), so a recording reads as one timeline.

A bad action (wrong length, NaN/Inf, wrong agent id) is rejected, counted and replaced by the last valid one; the
sim never dies on a message.
"""

from __future__ import annotations

import math
import time
import zlib
from collections import Counter
from typing import Any

import numpy as np
import yaml

from sim_bridge import SCENARIOS
from snd_monitor.nodes.ros_util import declare_typed_parameters, latched_qos, publish_diagnostics, stream_qos

# Disturbance key -> scenario setter; the scenario attribute of the same name holds the current value.
DISTURBANCES = {"wind": "set_wind", "goal_spread": "set_goal_spread"}
STATUS_PERIOD_S = 1.0
MARKER_PERIOD_S = 0.1


def parse_schedule(text: str) -> list[tuple[int, str, float]]:
    """Parse a disturbance schedule "STEP:KEY=VALUE; ..." (e.g. "0:wind=0; 300:wind=2; 700:wind=0").

    Returns [(step, key, value)] sorted by step. Keys: ``wind`` (wind_flocking, m/s^2) and ``goal_spread``
    (navigation, 1 = goals as spawned, 0 = merged at their centroid). Raises ValueError on anything else.
    """
    events = []
    for item in filter(None, (part.strip() for part in text.replace(",", ";").split(";"))):
        try:
            step_text, assignment = item.split(":", 1)
            key, value_text = assignment.split("=", 1)
            step, key, value = int(step_text), key.strip(), float(value_text)
        except ValueError as err:
            raise ValueError(f"disturbance_schedule entry {item!r} is not STEP:KEY=VALUE ({err})") from None
        if key not in DISTURBANCES:
            raise ValueError(f"disturbance_schedule entry {item!r}: unknown key {key!r} (supported: "
                             f"{', '.join(DISTURBANCES)})")
        if step < 0 or not math.isfinite(value):
            raise ValueError(f"disturbance_schedule entry {item!r}: step must be >= 0 and value finite")
        events.append((step, key, value))
    return sorted(events)


def make_scenario(name: str, args_text: str, seed: int, obs_noise: float):
    """Build the scenario from the node parameters (``scenario_args`` is a YAML/JSON mapping of kwargs)."""
    if name not in SCENARIOS:
        raise ValueError(f"scenario {name!r} unknown; choose one of {sorted(SCENARIOS)}")
    try:
        kwargs = yaml.safe_load(args_text) if args_text.strip() else {}
    except yaml.YAMLError as err:
        raise ValueError(f"scenario_args is not a YAML mapping: {err}") from None
    if not isinstance(kwargs, dict):
        raise ValueError(f"scenario_args must be a mapping such as '{{n_agents: 4}}', got {args_text!r}")
    try:
        scenario = SCENARIOS[name](seed=seed, obs_noise=obs_noise, **kwargs)
    except TypeError as err:
        raise ValueError(f"scenario_args for {name}: {err}") from None
    scenario.reset(seed=seed)
    return scenario


def marker_array(primitives: list[tuple], frame_id: str, stamp: Any):
    """visualization_msgs/MarkerArray from the scenario's render primitives (circles, lines, arrows, polygons)."""
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray

    out = MarkerArray()
    for idx, prim in enumerate(primitives):
        kind = prim[0]
        m = Marker()
        m.header.frame_id, m.header.stamp = frame_id, stamp
        m.ns, m.id, m.action = "sim", idx, Marker.ADD
        m.pose.orientation.w = 1.0
        m.color.a = 1.0
        m.color.r, m.color.g, m.color.b = _colour(prim)
        if kind == "circle":
            _, x, y, r = prim[:4]
            m.type = Marker.CYLINDER
            m.pose.position.x, m.pose.position.y = float(x), float(y)
            m.scale.x = m.scale.y = 2.0 * float(r)
            m.scale.z = 0.05
            if len(prim) > 5 and not prim[5]:
                m.color.a = 0.35
        elif kind in ("line", "arrow"):
            _, x0, y0, x1, y1 = prim[:5]
            m.type = Marker.ARROW if kind == "arrow" else Marker.LINE_STRIP
            m.points = [Point(x=float(x0), y=float(y0)), Point(x=float(x1), y=float(y1))]
            m.scale.x = 0.02
            m.scale.y = m.scale.z = 0.05 if kind == "arrow" else 0.0
        elif kind == "polygon":
            pts = [Point(x=float(px), y=float(py)) for px, py in prim[1]]
            m.type = Marker.LINE_STRIP
            m.points = pts + pts[:1]
            m.scale.x = 0.02
        else:
            continue
        out.markers.append(m)
    return out


def _colour(prim: tuple) -> tuple[float, float, float]:
    """A stable colour per primitive tag (the tag is the first non-numeric element after the geometry)."""
    tag = next((p for p in prim[1:] if isinstance(p, (str, tuple))), "x")
    h = (zlib.crc32(str(tag).encode()) % 360) / 360.0
    return (
        0.3 + 0.7 * abs(math.sin(math.pi * h)),
        0.3 + 0.7 * abs(math.sin(math.pi * (h + 0.33))),
        0.3 + 0.7 * abs(math.sin(math.pi * (h + 0.66))),
    )


class SimBridgeNode:
    """rclpy shell around a ``sim_bridge`` scenario (see the module docstring for topics and modes)."""

    def __init__(self):
        from diagnostic_msgs.msg import DiagnosticArray
        from rcl_interfaces.msg import SetParametersResult
        from rclpy.node import Node
        from rclpy.qos import QoSProfile
        from rosgraph_msgs.msg import Clock
        from snd_msgs.msg import Action, Observation
        from std_msgs.msg import Float64, Float64MultiArray, String, UInt32
        from visualization_msgs.msg import MarkerArray

        self._SetParametersResult = SetParametersResult
        self.node = node = Node("sim_bridge")
        prm = declare_typed_parameters(node, [
            ("scenario", "wind_flocking", "string", "scenario name"),
            ("scenario_args", "", "string", "YAML mapping of scenario kwargs"),
            ("seed", 0, "int", "seed of the scenario RNG"),
            ("mode", "lockstep", "string", "lockstep | realtime"),
            ("rate", 20.0, "double", "step rate cap (lockstep) or rate (realtime), Hz"),
            ("action_timeout", 0.5, "double", "lockstep wait for actions, s"),
            ("obs_noise", 0.0, "double", "uniform observation noise half-width"),
            ("disturbance_schedule", "", "string", "STEP:KEY=VALUE; ... (keys wind, goal_spread)"),
            ("max_total_steps", 0, "int", "stop stepping after this many steps (0 = never)"),
            ("frame_id", "world", "string", "frame of the markers"),
            ("min_observation_subscribers", 1, "int",
             "lockstep: matched subscribers each observation topic needs before step 0"),
            ("wind", -1.0, "double", "wind strength m/s^2 (wind_flocking); settable live; -1 = scenario default"),
        ])
        self.scenario_name, self.seed, self.mode = prm["scenario"], prm["seed"], prm["mode"]
        self.rate, self.action_timeout = prm["rate"], prm["action_timeout"]
        self.max_total_steps, self.frame_id = prm["max_total_steps"], prm["frame_id"]
        self.min_observers = prm["min_observation_subscribers"]
        scenario_args, obs_noise, schedule_text, wind0 = (
            prm["scenario_args"], prm["obs_noise"], prm["disturbance_schedule"], prm["wind"])

        if self.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {self.mode!r}")
        if not (self.rate >= 0 and math.isfinite(self.rate)) or (self.mode == "realtime" and self.rate <= 0):
            raise ValueError(f"rate must be >= 0 (and > 0 in realtime mode), got {self.rate}")
        if not self.action_timeout > 0:
            raise ValueError(f"action_timeout must be > 0 s, got {self.action_timeout}")
        self.schedule = parse_schedule(schedule_text)
        self.scenario = make_scenario(self.scenario_name, scenario_args, self.seed, obs_noise)
        if wind0 >= 0 and not hasattr(self.scenario, "set_wind"):
            raise ValueError(f"scenario {self.scenario_name} has no wind; drop the wind parameter")
        for _, key, _ in self.schedule:
            if not hasattr(self.scenario, DISTURBANCES[key]):
                raise ValueError(f"scenario {self.scenario_name} has no {key}; fix disturbance_schedule")
        if wind0 >= 0:
            self.scenario.set_wind(float(wind0))

        n, self.act_dim = self.scenario.n_agents, self.scenario.act_dim
        self.agent_ids = [f"agent_{i}" for i in range(n)]
        self.actions = np.zeros((n, self.act_dim))
        self.step = 0
        self.episode = 0
        self.pending: set[str] = set()
        self.waiting_since = 0.0
        self.last_step_time = 0.0
        self.counts: Counter[str] = Counter()
        self._status_t0, self._status_steps = time.monotonic(), 0
        self._last_markers = 0.0

        reliable, latched = stream_qos(), latched_qos()
        self._Observation, self._Float64, self._String = Observation, Float64, String
        self._Float64MultiArray, self._UInt32, self._Clock = Float64MultiArray, UInt32, Clock
        self.obs_pubs = {
            a: node.create_publisher(Observation, f"/{a}/observation", reliable) for a in self.agent_ids
        }
        self.action_subs = [
            node.create_subscription(Action, f"/{a}/action", lambda msg, i=i: self._on_action(i, msg), reliable)
            for i, a in enumerate(self.agent_ids)
        ]
        self.reward_pub = node.create_publisher(Float64MultiArray, "/sim/reward", reliable)
        self.episode_pub = node.create_publisher(UInt32, "/sim/episode", latched)
        self.disturbance_pub = node.create_publisher(Float64, "/sim/disturbance", latched)
        self.events_pub = node.create_publisher(String, "/sim/events", QoSProfile(depth=50))
        self.marker_pub = node.create_publisher(MarkerArray, "/sim/markers", QoSProfile(depth=2))
        self.clock_pub = (
            node.create_publisher(Clock, "/clock", QoSProfile(depth=10)) if self.mode == "lockstep" else None
        )
        self.diag_pub = node.create_publisher(DiagnosticArray, "/diagnostics", QoSProfile(depth=10))
        node.add_on_set_parameters_callback(self._on_parameters)

        self.episode_pub.publish(UInt32(data=0))
        self._apply_schedule(0)
        self._publish_disturbance()
        period = 1.0 / self.rate if self.mode == "realtime" else 0.002
        node.create_timer(period, self._on_timer)
        node.create_timer(STATUS_PERIOD_S, self._publish_status)
        node.get_logger().info(
            f"{self.scenario_name}: {n} agents, obs_dim {self.scenario.obs_dim}, act_dim {self.act_dim}, "
            f"mode {self.mode}, rate {self.rate} Hz"
        )
        # Lockstep waits until every robot is on the graph (a subscriber on its observation topic and a publisher
        # on its action topic) before publishing step 0, so no step is lost to discovery. Realtime starts at once.
        self.started = self.mode == "realtime"
        if self.started:
            self._publish_observations()

    # ------------------------------------------------------------------------------------------ callbacks
    def _on_action(self, index: int, msg) -> None:
        agent = self.agent_ids[index]
        data = np.frombuffer(msg.data, dtype=np.float32) if len(msg.data) else np.zeros(0, np.float32)
        reason = None
        if msg.agent_id and msg.agent_id != agent:
            reason = "wrong_agent_id"
        elif data.shape[0] != self.act_dim:
            reason = "wrong_length"
        elif not np.all(np.isfinite(data)):
            reason = "non_finite"
        if reason is not None:
            self.counts[f"rejected_action_{reason}"] += 1
            self.node.get_logger().warn(
                f"rejected action from {agent} ({reason}); holding the last valid one",
                throttle_duration_sec=2.0,
            )
            if self.mode == "lockstep" and msg.step == self.step:
                self.pending.discard(agent)  # answered, badly: hold its last action for this step
            return
        if self.mode == "lockstep" and msg.step != self.step:
            self.counts["late_or_early_action"] += 1
            return
        self.actions[index] = data
        self.pending.discard(agent)
        if self.mode == "lockstep" and not self.pending:
            self._on_timer()  # the last action of step t is in: step now rather than at the next timer tick

    def _team_present(self) -> bool:
        """Every observation publisher has >= min_observation_subscribers matched readers and every action
        subscription a matched writer (matched endpoints, not just graph entries: no message lost to discovery)."""
        return all(self.obs_pubs[a].get_subscription_count() >= self.min_observers for a in self.agent_ids) and all(
            sub.get_publisher_count() > 0 for sub in self.action_subs)

    def _on_timer(self) -> None:
        if self.max_total_steps and self.step >= self.max_total_steps:
            return
        now = time.monotonic()
        if not self.started:
            if not self._team_present():
                self.node.get_logger().info("lockstep: waiting for every agent's observation subscriber and action "
                                            "publisher", throttle_duration_sec=5.0)
                return
            self.started = True
            self._publish_observations()
            return
        if self.mode == "realtime":
            self._advance()
            return
        if self.pending:
            if now - self.waiting_since < self.action_timeout:
                return
            self.counts["action_timeouts"] += len(self.pending)
            self.node.get_logger().warn(
                f"step {self.step}: no action from {sorted(self.pending)} within "
                f"{self.action_timeout} s; holding their last actions",
                throttle_duration_sec=2.0,
            )
        if self.rate > 0 and now - self.last_step_time < 1.0 / self.rate:
            return
        self._advance()

    def _on_parameters(self, params):
        for prm in params:
            if prm.name == "wind":
                if not hasattr(self.scenario, "set_wind"):
                    return self._SetParametersResult(successful=False, reason="this scenario has no wind")
                try:
                    if prm.value >= 0:
                        self.scenario.set_wind(float(prm.value))
                except (TypeError, ValueError) as err:
                    return self._SetParametersResult(successful=False, reason=str(err))
                self._event(f"step={self.step} wind={float(prm.value)} (parameter)")
                self._publish_disturbance()
            elif prm.name in ("scenario", "scenario_args", "mode", "seed"):
                return self._SetParametersResult(successful=False, reason=f"{prm.name} is fixed at startup")
        return self._SetParametersResult(successful=True)

    # ------------------------------------------------------------------------------------------- stepping
    def _advance(self) -> None:
        """Step the physics with the held actions, then publish step+1's observations."""
        rewards, terminated, truncated, info = self.scenario.step(self.actions)
        self.step += 1
        self._status_steps += 1
        self.last_step_time = time.monotonic()
        reward_msg = self._Float64MultiArray(data=[float(r) for r in rewards])
        reward_msg.layout.dim = [_dim("agent", len(rewards), 1)]
        reward_msg.layout.dim[0].label = ",".join(self.agent_ids)
        self.reward_pub.publish(reward_msg)
        if terminated or truncated:
            self.episode += 1
            self.scenario.reset()
            self.episode_pub.publish(self._UInt32(data=self.episode))
            self._event(f"step={self.step} reset episode={self.episode} success={info.get('success')}")
        if self._apply_schedule(self.step):
            self._publish_disturbance()
        self._publish_observations()

    def _apply_schedule(self, step: int) -> bool:
        changed = False
        for at, key, value in self.schedule:
            if at == step:
                getattr(self.scenario, DISTURBANCES[key])(value)
                self._event(f"step={step} {key}={value}")
                changed = True
        return changed

    def _publish_observations(self) -> None:
        now = self.node.get_clock().now()
        if self.clock_pub is not None:
            sim_ns = int(round(self.step * self.scenario.dt * 1e9))
            clock = self._Clock()
            clock.clock.sec, clock.clock.nanosec = divmod(sim_ns, 1_000_000_000)
            self.clock_pub.publish(clock)
        stamp = now.to_msg()
        obs = self.scenario.observations()
        for i, agent in enumerate(self.agent_ids):
            msg = self._Observation(agent_id=agent, step=self.step)
            msg.header.stamp, msg.header.frame_id = stamp, self.frame_id
            msg.data = obs[i].astype(np.float32).tolist()
            self.obs_pubs[agent].publish(msg)
        self.pending = set(self.agent_ids)
        self.waiting_since = time.monotonic()
        if time.monotonic() - self._last_markers >= MARKER_PERIOD_S:
            self._last_markers = time.monotonic()
            _, prims = self.scenario.render_primitives()
            self.marker_pub.publish(marker_array(prims, self.frame_id, stamp))

    def _publish_disturbance(self) -> None:
        for key in DISTURBANCES:
            value = getattr(self.scenario, key, None)
            if value is not None:
                self.disturbance_pub.publish(self._Float64(data=float(value)))

    def _event(self, text: str) -> None:
        self.events_pub.publish(self._String(data=text))
        self.node.get_logger().info(text)

    def _publish_status(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

        now = time.monotonic()
        rate = self._status_steps / max(now - self._status_t0, 1e-9)
        self._status_t0, self._status_steps = now, 0
        status = DiagnosticStatus(name="sim_bridge", hardware_id=self.scenario_name)
        problems = sum(
            v for k, v in self.counts.items() if k.startswith("rejected") or k == "action_timeouts"
        )
        status.level = DiagnosticStatus.WARN if problems else DiagnosticStatus.OK
        status.message = f"step {self.step}, {rate:.1f} steps/s" + (
            f", {problems} action problems" if problems else ""
        )
        values = {"step": self.step, "episode": self.episode, "steps_per_s": f"{rate:.2f}", **self.counts}
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        publish_diagnostics(self.node, self.diag_pub, [status])


def _dim(label: str, size: int, stride: int):
    from std_msgs.msg import MultiArrayDimension

    return MultiArrayDimension(label=label, size=size, stride=stride)


def main(argv: list[str] | None = None) -> int:
    from snd_monitor.nodes.ros_util import run_node

    holder: dict[str, SimBridgeNode] = {}

    def make():
        holder["bridge"] = SimBridgeNode()
        return holder["bridge"].node

    return run_node(make, argv)


if __name__ == "__main__":
    raise SystemExit(main())
