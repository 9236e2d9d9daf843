"""Runs one route: the backend, the ego's bicycle model, the expert and the infraction monitor, tick by tick at
20 Hz; records a frame every `ticks_per_frame` ticks; writes the log when the route ends (the waypoint labels need
the whole trajectory). What a frame holds is built by `perception`, `foxglove` and `labels`; the row it returns is
the run index's (`index.RouteRow`)."""

from __future__ import annotations

import json
import math
import time as wallclock
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from promptdrive.common.definitions import COMMAND_NAMES
from promptdrive.common.errors import TimeLimitExceeded, time_limit
from promptdrive.common.hashing import uniform_of

from . import __version__, foxglove
from .agent import Agent, AgentOutput, Observation, Perception, PrivilegedView, SparsePlan, as_output
from .backends.base import Backend
from .config import CollectConfig, RouteSpec
from .expert import EXPERT_PRESETS, Expert, ExpertDecision
from .geometry import gps_of, world_to_ego
from .index import AgentStats, RouteRow
from .infractions import Infraction, InfractionMonitor
from .labels import expert_rollout, waypoint_labels
from .logformat import (
    DAGGER_LABELS, LOG_FORMAT_VERSION, METADATA_PLAN, METADATA_ROUTE, METADATA_SENSORS, RECOVERY_LABELS,
    TOPIC_AFFORDANCES, TOPIC_AGENT, TOPIC_EGO, TOPIC_EXPERT, TOPIC_INFRACTION, TOPIC_OBJECTS, TOPIC_ROUTE,
    TOPIC_ROUTE_MAP, TOPIC_SUMMARY, TOPIC_WAYPOINTS, AgentFrame, Affordances, EgoFrame, ExpertFrame, ObjectFrame,
    ObjectsFrame, RouteFrame, RouteSummary, from_message, rounded, to_message,
)
from .perception import OBJECT_RADIUS, affordances, object_record
from .perturbation import episode_at, perturbed, plan_episodes, shifted, start_offset
from .roadmap import RoadMap
from .scenarios import ScenarioDirector, plan_events, scenario_rates
from .sensors.rig import SensorFrame, SensorRig
from .sensors.weather import PRESETS
from .routes import DENSE_SPACING, Route
from .towns import TOWNS
from .vehicle_model import ROAD_FRICTION, BicycleModel
from .world import Actor, Control, EgoState
from .writer import RouteLogWriter

NEXT_ROUTE_POINTS = 30  # dense route points ahead given per frame


class StageTimes:
    """Wall time spent per stage of collection, accumulated over routes (benchmarks/collect.py prints it)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._last = wallclock.perf_counter()

    def lap(self, stage: str) -> None:
        """Charge the time since the previous lap to `stage`."""
        now = wallclock.perf_counter()
        self.seconds[stage] += now - self._last
        self._last = now


@dataclass(frozen=True)
class AgentDriving:
    """How an agent drives a route (pd-eval, DAgger mining): the options that travel together through run_route."""

    agent: Agent
    hz: float = 10.0  # calls per second; its control is held in between
    timeout: float | None = None  # [s] per call; a call past it fails the route
    dagger_beta: float | None = None  # DAgger: the chance per call that the expert's control is applied instead
    privileged: bool = False  # a diagnostic the evaluator marks as such: its act() is also given the expert's plan


def run_route(backend: Backend, spec: RouteSpec, config: CollectConfig, run_name: str, log_path: Path,
              times: StageTimes | None = None, agent: Agent | None = None, agent_hz: float = 10.0,
              agent_timeout: float | None = None, traffic_seed: int | None = None,
              dagger_beta: float | None = None, agent_privileged: bool = False) -> RouteRow:
    """Drive the route, write its log at `log_path` and return its row of the run's index.

    Without `agent` the expert drives. With one (pd-eval), the agent drives at `agent_hz` (its control held in
    between) from what a real car has (agent.Observation), while the expert still labels every frame; an agent
    call that raises or runs past `agent_timeout` seconds ends the route as failed with the reason.
    `traffic_seed` starts the background traffic from another seed than the route's (evaluation seeds).
    `dagger_beta` (DAgger mining, with an agent): at each agent call the expert's control is applied instead of the
    agent's with this probability (seeded by the route), and the frames are labelled with what the expert would do
    (its control, and its rollout's waypoints: labels.expert_rollout), so the log teaches the expert's action in the
    states the agent drives into; the applied control is the agent output's and the next frame's previous control."""
    started = wallclock.perf_counter()
    lap = (times or StageTimes()).lap
    lap("other")
    driving = (AgentDriving(agent, agent_hz, agent_timeout, dagger_beta, agent_privileged) if agent is not None
               else None)
    run = _RouteRun(backend, spec, config, spec.seed if traffic_seed is None else traffic_seed, driving, lap)
    lap("start")
    while run.running and run.tick():
        pass
    score = run.finish(run_name, log_path)
    lap("log")
    return run.row(log_path, score, wallclock.perf_counter() - started)


class _RouteRun:
    """One route's world and what it has recorded so far, advanced one tick at a time."""

    def __init__(self, backend: Backend, spec: RouteSpec, config: CollectConfig, traffic_seed: int,
                 driving: AgentDriving | None, lap):
        self.backend, self.spec, self.config, self.traffic_seed, self.lap = backend, spec, config, traffic_seed, lap
        town = TOWNS[spec.town]
        route = self.route = backend.sample_route(town, spec.index, spec.seed, spec.length_m)
        self.ego = backend.start_route(town, route, traffic_seed, spec.density)
        # Recovery data (expert collection only): perturbed episodes, a start beside the lane centre (before the
        # first look at the world, so that frame 0 sees the car where it is).
        recovery = self.recovery = driving is None and (config.perturb > 0 or config.start_offset > 0)
        self.offset = start_offset(spec.seed, config.start_offset) if recovery else 0.0
        if self.offset:
            x, y = shifted(self.ego.x, self.ego.y, self.ego.yaw, self.offset)
            self.ego = replace(self.ego, x=x, y=y)
        roadmap = self.roadmap = backend.roadmap(town)
        self.expert = Expert(route, dt=backend.dt, config=EXPERT_PRESETS[config.expert], roadmap=roadmap)
        self.monitor = InfractionMonitor(route, roadmap)
        self.weather = PRESETS[spec.weather]
        self.model = BicycleModel(dt=backend.dt, mu=ROAD_FRICTION[self.weather.surface])
        self.rig = sensor_rig(config.sensors)
        self.max_ticks = int(math.ceil((self.monitor.timeout + 1.0) / backend.dt))
        self.director = ScenarioDirector(route, roadmap, plan_events(route, roadmap, spec.simulator, spec.seed,
                                                                     scenario_rates(config.scenarios)), backend.dt)

        self.trajectory: list[tuple[float, float, float]] = []  # ego pose at every tick, for the waypoint labels
        self.frames: list[tuple[int, float, dict]] = []  # (tick, time, messages by topic)
        self.events: list[Infraction] = []
        self.states = backend.signal_states(route, 0.0)
        self.scripted = self.director.update(0.0, self.ego, 0.0, [], self.states)
        self.actors = _with_scripted(backend.actors(self.ego, OBJECT_RADIUS), self.scripted, self.ego)
        self.previous = Control(0.0, 0.0, 0.0)  # the control applied at the previous tick (none before the first)
        self.driver = (_AgentDriver(driving.agent, route, self.rig, driving.hz, driving.timeout, backend.dt,
                                    driving.privileged) if driving is not None else None)
        self.dagger_beta = driving.dagger_beta if driving is not None else None
        self.dagger = self.dagger_beta is not None
        self.expert_turn = False  # DAgger: the expert drives until the agent's next call
        self.episodes = plan_episodes(spec.seed, config.perturb, self.monitor.timeout) if recovery else []
        self.perturbing = False  # this tick's applied control is a perturbed one
        self.perturbed_frames: dict[int, list[float]] = {}  # frame index -> the control applied there
        self.perturbed_events: list[str] = []  # the kinds of the infractions of perturbed ticks
        # Whose control labels a frame: the expert's where it is not what was applied (DAgger, recovery data).
        self.expert_labels = self.dagger or recovery
        self.tick_count = 0

    @property
    def running(self) -> bool:
        return not self.monitor.done and self.tick_count < self.max_ticks

    def tick(self) -> bool:
        """One tick: the expert's decision, the sensors, the agent, the frame, the world's step. False when the
        agent failed (the route ends before this tick's step)."""
        lap, driver, tick = self.lap, self.driver, self.tick_count
        decision = self.expert.act(self.ego, self.actors, self.states)
        self.trajectory.append((self.ego.x, self.ego.y, self.ego.yaw))
        lap("expert")
        shot = None
        if self.rig.enabled and (tick % self.config.ticks_per_frame == 0 or (driver is not None and driver.due(tick))):
            shot = self.rig.capture(self.roadmap, self.ego, self.actors,
                                    self.backend.light_states(self.roadmap, self.ego), self.weather, self.spec.seed,
                                    len(self.frames), points=self.config.viewable)
            lap("sensors")
        applied = decision.control
        if driver is not None:
            applied = driver.control(tick, self.ego, self.previous, self.expert.tracker.index, shot,
                                     lambda: self._privileged_view(decision))
            if driver.failure:
                return False
            if self.dagger and driver.due(tick):
                self.expert_turn = uniform_of("dagger", self.traffic_seed, self.spec.index, tick) < self.dagger_beta
            if self.expert_turn:
                applied = decision.control
            lap("agent")
        elif self.episodes:
            episode = episode_at(self.episodes, tick * self.backend.dt)
            if episode is not None:
                applied = perturbed(decision.control, episode, self.ego.speed)
            self.perturbing = applied != decision.control
        if tick % self.config.ticks_per_frame == 0:
            self._record_frame(decision, applied, shot)
        self._advance(applied)
        return True

    def _privileged_view(self, decision: ExpertDecision) -> PrivilegedView:
        """What a privileged diagnostic agent is given: the expert's plan from this tick's state, and this tick's
        perception as the frame recorded now would hold it (through the log's own encoding)."""
        def plan() -> list[tuple[float, float]]:
            rollout = expert_rollout(self.expert, self.model, self.ego, decision.control, self.actors, self.states)
            return [tuple(p) for p in rollout.points]

        def perception() -> Perception:
            objects, seen = _perception_records(self.ego, decision, self.route, self.roadmap, self.expert,
                                                self.actors, self.states)
            plan = _route_frame(self.ego, self.route, self.expert.tracker.index)
            return Perception(objects=_as_logged(TOPIC_OBJECTS, ObjectsFrame(objects)).objects,
                              plan=_as_logged(TOPIC_ROUTE, plan), affordances=_as_logged(TOPIC_AFFORDANCES, seen))

        return PrivilegedView(decision.control, plan, perception)

    def _record_frame(self, decision: ExpertDecision, applied: Control, shot: SensorFrame | None) -> None:
        """This tick's frame: its messages by topic (DAgger's label the expert's control and rollout)."""
        index, t = len(self.frames), self.tick_count * self.backend.dt
        msgs = _frame_messages(index, t, self.ego, decision, decision.control if self.expert_labels else applied,
                               self.previous, self.route, self.roadmap, self.expert, self.actors, self.states)
        if self.expert_labels:
            msgs[TOPIC_WAYPOINTS] = to_message(TOPIC_WAYPOINTS, expert_rollout(
                self.expert, self.model, self.ego, decision.control, self.actors, self.states), frame=index)
        if self.driver is not None:
            msgs[TOPIC_AGENT] = self.driver.message(index)
        if self.perturbing:
            self.perturbed_frames[index] = [rounded(v, 5) for v in (applied.steer, applied.throttle, applied.brake)]
        self.lap("frame")
        if shot is not None:
            msgs.update(foxglove.sensor_messages(t, shot, self.config.viewable))
        self.frames.append((self.tick_count, t, msgs))

    def _advance(self, applied: Control) -> None:
        """The ego's and the world's step, what the ego then sees, and the infractions."""
        backend, lap = self.backend, self.lap
        self.ego = self.model.step(self.ego, applied)
        self.previous = applied
        backend.mirror(self.scripted)
        backend.step(self.ego)
        self.tick_count += 1
        lap("simulate")
        t = self.tick_count * backend.dt
        actors = backend.actors(self.ego, OBJECT_RADIUS)
        self.states = backend.signal_states(self.route, self.monitor.tracker.s)
        self.scripted = self.director.update(t, self.ego, self.expert.tracker.s, actors, self.states)
        self.actors = _with_scripted(actors, self.scripted, self.ego)
        lap("observe")
        events = self.monitor.update(t, self.ego, self.actors, self.states)
        if self.perturbing:
            self.perturbed_events += [e.kind for e in events]
        self.events.extend(events)
        lap("monitor")

    def finish(self, run_name: str, log_path: Path):
        """Ends the route: its score, and its log (the waypoint labels need the whole trajectory)."""
        self.trajectory.append((self.ego.x, self.ego.y, self.ego.yaw))
        score = self.monitor.score()
        sensors = {"calibration": json.dumps(self.rig.calibration(), sort_keys=True),
                   "weather": json.dumps(self.weather.to_dict(), sort_keys=True)}
        _write_log(log_path, self._metadata(run_name), sensors, self.route, self.frames, self.events,
                   self.trajectory, self.backend.dt, score, self.tick_count)
        return score

    def _metadata(self, run_name: str) -> dict:
        spec, config = self.spec, self.config
        meta = {
            "run": run_name, "route": str(spec.index), "town": spec.town, "simulator": spec.simulator,
            "seed": str(spec.seed), "density": spec.density, "weather": spec.weather,
            "record_hz": str(config.record_hz), "tick_hz": str(round(1 / self.backend.dt)),
            "config": json.dumps(config.to_dict(), sort_keys=True), "config_hash": config.digest,
            "log_format_version": str(LOG_FORMAT_VERSION), "promptdrive_version": __version__,
            "vehicle": json.dumps(self.model.parameters(), sort_keys=True),
            "expert": json.dumps(self.expert.config.to_dict(), sort_keys=True),
            "scenarios": json.dumps(self.director.record(), sort_keys=True),
            "expert_events": json.dumps(self.expert.events, sort_keys=True),
        }
        if self.dagger:
            meta["labels"] = json.dumps({"kind": DAGGER_LABELS, "beta": self.dagger_beta,
                                         "waypoints": "expert_rollout"})
        if self.recovery:
            meta["labels"] = json.dumps({"kind": RECOVERY_LABELS, "waypoints": "expert_rollout"})
            meta["perturbation"] = json.dumps({
                "share": self.config.perturb, "start_offset_m": round(self.offset, 3),
                "episodes": [e.to_list() for e in self.episodes if e.start < self.tick_count * self.backend.dt],
                "frames": {str(k): v for k, v in self.perturbed_frames.items()},
                "infractions": self.perturbed_events}, sort_keys=True)
        return meta

    def row(self, log_path: Path, score, wall_s: float) -> RouteRow:
        """The route's row of the run's index."""
        driver, ticks = self.driver, self.tick_count
        failure = "" if score.status == "completed" else score.status.removeprefix("failed: ")
        if driver is not None and driver.failure:
            failure = driver.failure
        return RouteRow.driven(self.spec, f"routes/{log_path.name}", failure, length_m=round(self.route.length, 2),
                               frames=len(self.frames), ticks=ticks, sim_time_s=round(ticks * self.backend.dt, 3),
                               wall_time_s=round(wall_s, 3), score=score,
                               agent=driver.stats() if driver is not None else None,
                               perturbed_infractions=len(self.perturbed_events) if self.recovery else None)


def _with_scripted(actors: list[Actor], scripted: list[Actor], ego: EgoState) -> list[Actor]:
    """The backend's actors and the scenarios' scripted ones within the object radius, sorted by id."""
    near = [a for a in scripted if math.hypot(a.x - ego.x, a.y - ego.y) <= OBJECT_RADIUS]
    if not near:
        return actors
    return sorted(actors + near, key=lambda a: a.id)


class _AgentDriver:
    """Calls an agent at its rate with what a real car has, holds its control in between, times its calls, and
    turns an exception or a timeout into the route's failure."""

    def __init__(self, agent: Agent, route: Route, rig: SensorRig, hz: float, timeout: float | None, dt: float,
                 privileged: bool = False):
        self.agent, self.route, self.timeout, self.dt, self.privileged = agent, route, timeout, dt, privileged
        self.every = max(1, int(round(1.0 / (hz * dt))))
        self.held = Control(0.0, 0.0, 1.0)  # braking until the first answer
        self.last: AgentOutput | None = None
        self.latencies: list[float] = []
        self.requeries = self.parse_failures = self.uncertainty_triggers = 0
        self.failure = ""
        targets = [tuple(map(float, p)) for p in route.far_targets]
        plan = SparsePlan(targets, [gps_of(x, y) for x, y in targets],
                          [COMMAND_NAMES[int(c)] for c in route.far_commands], rig.calibration(), route.length)
        self._call("setup", lambda: agent.setup(plan))

    def due(self, tick: int) -> bool:
        return tick % self.every == 0

    def _call(self, what: str, fn):
        started = wallclock.perf_counter()
        try:
            with time_limit(self.timeout, f"the agent's {what}"):
                result = fn()
        except TimeLimitExceeded as e:
            self.failure = f"agent_timeout: {e}"
            return None
        except (Exception, SystemExit) as e:  # noqa: BLE001 - any error (or exit) of the agent fails its route only
            self.failure = f"agent_error: {type(e).__name__}: {e}"[:300]
            return None
        if what == "act":  # the latency of a call to drive (setup loads models: not a driving call)
            self.latencies.append(wallclock.perf_counter() - started)
        return result

    def control(self, tick: int, ego: EgoState, previous: Control, index: int, shot: SensorFrame | None,
                privileged: Callable[[], PrivilegedView] | None = None) -> Control:
        if self.failure or not self.due(tick):
            return self.held
        lat, lon = gps_of(ego.x, ego.y)
        far = self.route.far_targets[_far_ahead(self.route, index)]
        obs = Observation(time=round(tick * self.dt, 3), speed=ego.speed,
                          last_control=previous, command=COMMAND_NAMES[int(self.route.command[index])],
                          target_point=tuple(float(v) for v in world_to_ego(far, ego.x, ego.y, ego.yaw)[0]),
                          gps=(lat, lon), compass=ego.yaw,
                          camera_jpeg=shot.jpeg if shot is not None else None,
                          range_cm=shot.range_cm if shot is not None else None)
        if self.privileged and privileged is not None:  # a diagnostic the evaluator marks, never a scored driver
            result = self._call("act", lambda: self.agent.act(obs, privileged()))
        else:
            result = self._call("act", lambda: self.agent.act(obs))
        if self.failure:
            return self.held
        try:
            out = as_output(result)
        except TypeError as e:  # None too: the agent's fault, not a brake
            self.failure = f"agent_error: {e}"
            return self.held
        c = out.control
        if not all(math.isfinite(v) for v in (c.steer, c.throttle, c.brake)):  # clipping would turn NaN into a value
            self.failure = (f"agent_error: a non-finite control (steer {c.steer}, throttle {c.throttle}, "
                            f"brake {c.brake})")
            return self.held
        self.last = out
        self.requeries += out.requeries
        self.parse_failures += out.parse_failed
        self.uncertainty_triggers += out.uncertainty_triggered
        self.held = out.control.clipped()
        return self.held

    def message(self, frame: int) -> dict:
        out = self.last
        c = self.held
        waypoints = out.waypoints if out is not None and out.waypoints is not None else []
        return to_message(TOPIC_AGENT, AgentFrame(
            steer=rounded(c.steer, 5), throttle=rounded(c.throttle, 5), brake=rounded(c.brake, 5),
            waypoints=[[rounded(x), rounded(y)] for x, y in waypoints],
            text="" if out is None or out.text is None else out.text,
            uncertainty=None if out is None or out.uncertainty is None else rounded(out.uncertainty, 4),
            requeries=0 if out is None else out.requeries, parse_failed=bool(out and out.parse_failed),
            latency_ms=rounded(self.latencies[-1] * 1000, 2) if self.latencies else 0.0,
            uncertainty_triggered=bool(out and out.uncertainty_triggered),
            own_control=[rounded(v, 5) for v in (out.extra.get("own_control", []) if out is not None else [])],
            proposal=[rounded(v, 5) for v in (out.extra.get("proposal", []) if out is not None else [])],
            proposal_waypoints=[[rounded(x), rounded(y)] for x, y in (
                out.extra.get("proposal_waypoints", []) if out is not None else [])],
            guard_reason="" if out is None else out.extra.get("guard_reason", ""),
            guard_gap_m=_rounded_or_none(out, "guard_gap_m"), guard_speed=_rounded_or_none(out, "guard_speed"),
            head_speed=_rounded_or_none(out, "head_speed"), head_hold=_rounded_or_none(out, "head_hold")),
            frame=frame)

    def stats(self) -> AgentStats:
        lat = np.array(self.latencies or [0.0]) * 1000
        return AgentStats(agent_calls=len(self.latencies),
                          agent_latency_p50_ms=round(float(np.percentile(lat, 50)), 3),
                          agent_latency_p95_ms=round(float(np.percentile(lat, 95)), 3), requeries=self.requeries,
                          parse_failures=self.parse_failures, uncertainty_triggers=self.uncertainty_triggers)


def _rounded_or_none(out, key: str) -> float | None:
    """An agent output's optional number `key` as the log writes it."""
    return None if out is None or out.extra.get(key) is None else rounded(out.extra[key])


def _far_ahead(route: Route, i: int) -> int:
    """The index of the next far target ahead of the progress point i (the last one once all are behind)."""
    return min(int(np.searchsorted(route.far_index, i + 1, side="right")), len(route.far_index) - 1)


# --- one frame's messages -----------------------------------------------------------------------------------------

def _frame_messages(index: int, t: float, ego: EgoState, decision: ExpertDecision, applied: Control,
                    previous: Control, route: Route, roadmap: RoadMap, expert: Expert, actors: list[Actor],
                    states: dict[int, str]) -> dict:
    """The frame's messages by topic. `applied` is the control the car got (the expert's when it drives, an
    agent's in an evaluation; /expert/decision keeps the expert's own)."""
    i = expert.tracker.index
    lat, lon = gps_of(ego.x, ego.y)
    objects, seen = _perception_records(ego, decision, route, roadmap, expert, actors, states)
    return {
        TOPIC_EGO: to_message(TOPIC_EGO, _ego_frame(ego, lat, lon, applied, previous, decision, route, i),
                              frame=index, time=rounded(t, 3)),
        TOPIC_ROUTE: to_message(TOPIC_ROUTE, _route_frame(ego, route, i), frame=index),
        TOPIC_OBJECTS: to_message(TOPIC_OBJECTS, ObjectsFrame(objects), frame=index),
        TOPIC_AFFORDANCES: to_message(TOPIC_AFFORDANCES, seen, frame=index),
        TOPIC_EXPERT: to_message(TOPIC_EXPERT, _expert_frame(decision), frame=index),
        **foxglove.frame_views(t, ego, lat, lon, actors),
    }


def _as_logged(topic: str, body):
    """`body` as a reader gets it back from a log: through the topic's own encoding and decoding."""
    return from_message(topic, to_message(topic, body, frame=0))


def _perception_records(ego: EgoState, decision: ExpertDecision, route: Route, roadmap: RoadMap, expert: Expert,
                        actors: list[Actor], states: dict[int, str]) -> tuple[list[ObjectFrame], Affordances]:
    """/perception/objects' records and /perception/affordances of this tick."""
    i = expert.tracker.index
    objects = [object_record(a, ego, route, expert.route_headings, roadmap, i) for a in actors]
    return objects, affordances(ego, decision, route, roadmap, i, objects, states, expert.cleared_stop_signs)


def _ego_frame(ego: EgoState, lat: float, lon: float, applied: Control, previous: Control,
               decision: ExpertDecision, route: Route, i: int) -> EgoFrame:
    return EgoFrame(
        x=rounded(ego.x), y=rounded(ego.y), yaw=rounded(ego.yaw, 5), latitude=round(lat, 9),
        longitude=round(lon, 9), speed=rounded(ego.speed), accel=rounded(ego.accel),
        yaw_rate=rounded(ego.yaw_rate, 5), steer=rounded(applied.steer, 5), throttle=rounded(applied.throttle, 5),
        brake=rounded(applied.brake, 5), target_speed=rounded(decision.target_speed),
        speed_limit=rounded(route.speed_limit[i]), prev_steer=rounded(previous.steer, 5),
        prev_throttle=rounded(previous.throttle, 5), prev_brake=rounded(previous.brake, 5),
    )


def _route_frame(ego: EgoState, route: Route, i: int) -> RouteFrame:
    ahead = _far_ahead(route, i)
    far = route.far_targets[ahead]
    nxt = route.dense[i + 1 : i + 1 + NEXT_ROUTE_POINTS]
    return RouteFrame(
        command=int(route.command[i]), command_name=COMMAND_NAMES[int(route.command[i])],
        far_target=[rounded(v) for v in world_to_ego(far, ego.x, ego.y, ego.yaw)[0]],
        far_target_world=[rounded(far[0]), rounded(far[1])], far_command=int(route.far_commands[ahead]),
        next_points=np.round(world_to_ego(nxt, ego.x, ego.y, ego.yaw), 3).tolist() if len(nxt) else [],
        progress_m=rounded(i * DENSE_SPACING, 1), remaining_m=rounded(route.length - i * DENSE_SPACING, 1),
    )


def _expert_frame(decision: ExpertDecision) -> ExpertFrame:
    control = decision.control
    return ExpertFrame(
        reason=decision.reason, target_speed=rounded(decision.target_speed), blocker_id=decision.blocker_id,
        aim=[rounded(decision.aim[0]), rounded(decision.aim[1])], cause=decision.cause,
        emergency=decision.emergency,
        control=[rounded(control.steer, 5), rounded(control.throttle, 5), rounded(control.brake, 5)],
        cause_distance=None if decision.cause_distance is None else rounded(decision.cause_distance, 2),
    )


# --- sensors -------------------------------------------------------------------------------------------------------

_RIGS: dict[str, SensorRig] = {}


def sensor_rig(sensors: str) -> SensorRig:
    """One rig per process and sensor choice (its camera tables take a while to build)."""
    if sensors not in _RIGS:
        _RIGS[sensors] = SensorRig(sensors)
    return _RIGS[sensors]


# --- the log -------------------------------------------------------------------------------------------------------

def _write_log(path: Path, meta: dict, sensors: dict, route: Route, frames: list, events: list[Infraction],
               trajectory: list, dt: float, score, ticks: int) -> None:
    with RouteLogWriter(path) as log:
        log.metadata(METADATA_ROUTE, meta)
        log.metadata(METADATA_PLAN, {"route": route.to_json()})
        log.metadata(METADATA_SENSORS, sensors)
        for static in foxglove.static_sensor_messages(json.loads(sensors["calibration"])):
            log.write(*static)
        log.write(TOPIC_ROUTE_MAP, 0.0, foxglove.route_line(route))
        pending = list(events)
        for index, (tick, t, msgs) in enumerate(frames):
            while pending and pending[0].time <= t:
                event = pending.pop(0)
                log.write(TOPIC_INFRACTION, event.time, to_message(TOPIC_INFRACTION, event))
            if TOPIC_WAYPOINTS not in msgs:  # DAgger frames carry the expert's rollout already
                msgs[TOPIC_WAYPOINTS] = to_message(TOPIC_WAYPOINTS, waypoint_labels(trajectory, tick, dt),
                                                   frame=index)
            for topic, payload in msgs.items():
                log.write(topic, t, payload)
        for event in pending:
            log.write(TOPIC_INFRACTION, event.time, to_message(TOPIC_INFRACTION, event))
        summary = RouteSummary(**vars(score), frames=len(frames), ticks=ticks)
        log.write(TOPIC_SUMMARY, ticks * dt, to_message(TOPIC_SUMMARY, summary))
