"""Scenario events: the situations CARLA's leaderboard scenarios test (docs/design.md section 5, "Scenario
events"), planned per route from its seed at configurable rates, and played by scripted actors.

A scripted actor moves on a fixed script relative to the route (a pedestrian stepping off the kerb, a car cutting
in); the runner adds it to the actors every consumer sees (expert, monitor, sensors, log), and the backend mirrors
scripted vehicles into its simulator so that the background traffic reacts to them as it does to the ego.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from promptdrive.common.definitions import light_colour

from .roadmap import RoadMap
from .geometry import resample_polyline, wrap_angle
from .routes import DENSE_SPACING, Route
from .vehicle_model import EGO_LENGTH
from .world import Actor, EgoState

SCENARIO_KINDS = ("pedestrian_crossing", "cyclist_crossing", "parked_vehicle", "sudden_braking", "cut_in",
                  "red_light_runner")
DEFAULT_RATES = {  # [events per km of route]
    "pedestrian_crossing": 1.0, "cyclist_crossing": 0.5, "parked_vehicle": 0.5, "sudden_braking": 1.0,
    "cut_in": 1.0, "red_light_runner": 0.5,
}
# Where a kind fits: highway-env has no pedestrians, sidewalks or traffic lights.
SIMULATOR_KINDS = {"sumo": SCENARIO_KINDS, "highway": ("parked_vehicle", "sudden_braking", "cut_in")}
SCENARIO_SALT = 0x5CE7A  # the scenario plan's seed is (route seed, this): the traffic's own draws stay as they were
MAX_RATE = 20.0  # [events per km] the most a kind may be asked for

START_MARGIN = 50.0  # [m] no event this close to the route's start or end (the ego accelerating, stopping)
EVENT_SPACING = 60.0  # [m] at least between two events of a route
JUNCTION_CLEARANCE = 20.0  # [m] mid-block events keep this far from junctions
PLACEMENT_TRIES = 20
CLEAR_AHEAD = 10.0  # [m] past a mid-block event's point kept free of junctions (more for the kinds that need room)
FREE_SIDE_CHECKS = (-20.0, 0.0, 20.0, 40.0)  # [m] from the event, where the same next lane must run beside the route
ARRIVAL_MIN_SPEED = 2.0  # [m/s] the ego's time to reach an event is taken at least at this speed
SIDEWALK_OFFSET = 2.5  # [m] beyond the lane's edge, where crossers start and end
CROSSER_SPEED = {"pedestrian": 1.4, "bicycle": 4.0}  # [m/s]
CROSSER_SIZE = {"pedestrian": (0.5, 0.5, 1.8), "bicycle": (1.8, 0.6, 1.7)}  # [m] length, width, height
CROSSER_LEAD = 1.0  # [s] a crosser reaches the ego's lane this long before the ego would reach it
CROSSER_APPEAR = 60.0  # [m] and it starts only once the ego is this close to the crossing
CAR_SIZE = (4.5, 1.9, 1.5)  # [m]
PARKED_APPEAR = 70.0  # [m] a parked vehicle is placed when the ego is this far from it (beyond perception)
PARKED_GIVE_UP = 30.0  # [m] ego front to the parked vehicle: closer than this with no room to place it, skipped
CLEARANCE = 8.0  # [m] a scripted vehicle appears only where no other actor is this close
PASSED_GIVE_UP = 60.0  # [m] the ego this far past an event's point with no room to place its car: skipped
ROUTE_OVERRUN = 5.0  # [m] a scripted car this far past the route's end is gone
BRAKER_AHEAD = 40.0  # [m] the braking car appears this far ahead of the ego's centre
BRAKER_SHARE = 0.9  # of the ego's speed (or the lane's limit), so the ego closes in
BRAKER_LIMIT_SHARE = 0.6  # of the lane's limit: the ego's speed taken at least at this
BRAKER_MIN_SPEED = 3.0  # [m/s] the braking car drives at least this fast
BRAKER_ROOM = 30.0  # [m] past where the braking car appears, kept free of junctions for its stop
BRAKER_DELAY = 2.0  # [s] after it appears, it brakes (or sooner, once the ego is this close:)
BRAKER_TRIGGER_GAP = 12.0  # [m] bumper gap at which it brakes (plus 1 s of the ego's speed)
BRAKER_DECEL = 6.0  # [m/s^2] sudden: above the 4 m/s^2 comfort bound
BRAKER_HOLD = 2.0  # [s] standing before it drives off
DRIVE_OFF_ACCEL = 2.0  # [m/s^2]
CUT_IN_BEHIND = 20.0  # [m] the cutting car appears this far behind the ego, in the next lane
CUT_IN_EXTRA_SPEED = 4.0  # [m/s] faster than the ego, to overtake it
CUT_IN_GAP = 3.0  # [m] its rear this far ahead of the ego's front bumper when it starts to change lanes
CUT_IN_DURATION = 2.5  # [s] of the lane change
CUT_IN_SLOWDOWN = 3.0  # [m/s] below the ego's speed at the start, after merging
CUT_IN_MIN_SPEED = 2.0  # [m/s] the ego's speed taken at least at this (the cutting car's before and after merging)
CUT_IN_EASE_DECEL = 1.5  # [m/s^2] how the cutting car slows once in front
CUT_IN_ROOM = 60.0  # [m] past the event's point kept free of junctions for the pass and the merge
RUNNER_SPEED = 10.0  # [m/s] the red-light runner's
RUNNER_TRIGGER = 40.0  # [m] ego front to the stop line when the runner may start (on the ego's green)
RUNNER_REACH = 35.0  # [m] of crossing road the runner drives before the junction, and as much after its entry
RUNNER_LANE_REACH = 25.0  # [m] a crossing lane must end this close to the ego's stop line
RUNNER_ANGLES = (60, 120)  # [deg] between the crossing lane's heading and the ego's approach
RUNNER_APPROACH = 3.0  # [m] before the stop line, where the ego's approach heading is taken
RUNNER_MIN_APPROACH = 20  # [m] (dense points) of crossing lane the runner needs before the junction
RUNNER_MISSED = 2.0  # [m] the ego's front this far past the line before the runner started: skipped
RUNNER_ENTRY_DELAY = 1.0  # [s] the runner enters the junction this long after the ego would reach its stop line
SIGNAL_MATCH = 0.01  # [m] a signal this close to the event's point is the runner's light
LEAVE_DISTANCE = 80.0  # [m] a scripted actor this far from the ego (LEAVE_AFTER after it appeared) is removed
LEAVE_AFTER = 2.0  # [s]


@dataclass(frozen=True)
class _KindSpec:
    """Where a kind of event is placed, and when its start, blocked by other actors, is given up."""

    at_light: bool = False  # at a traffic light with a crossing road for the runner (else mid-block)
    clear_ahead: float = CLEAR_AHEAD  # [m] past a mid-block event's point kept free of junctions
    free_side: bool = False  # needs a same-direction lane beside the route's (its car comes from it or passes in it)
    give_up_within: float | None = None  # [m] ego front to the event's point under which it is skipped (None: never)


KIND_SPECS = {
    "pedestrian_crossing": _KindSpec(),
    "cyclist_crossing": _KindSpec(),
    "parked_vehicle": _KindSpec(free_side=True, give_up_within=PARKED_GIVE_UP),
    "sudden_braking": _KindSpec(clear_ahead=BRAKER_AHEAD + BRAKER_ROOM, give_up_within=-PASSED_GIVE_UP),
    "cut_in": _KindSpec(clear_ahead=CUT_IN_ROOM, free_side=True, give_up_within=-PASSED_GIVE_UP),
    "red_light_runner": _KindSpec(at_light=True),
}
CROSSER_CLASS = {"pedestrian_crossing": "pedestrian", "cyclist_crossing": "bicycle"}


def scenario_rates(text: str) -> dict[str, float]:
    """`none`, `default`, or comma-separated `kind=rate` pairs in events per km (after `default,` they change the
    defaults); ValueError names what is wrong."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if parts == ["none"]:
        return {}
    rates: dict[str, float] = {}
    for p in parts:
        if p == "default":
            rates.update(DEFAULT_RATES)
            continue
        kind, sep, value = p.partition("=")
        if not sep or kind not in SCENARIO_KINDS:
            raise ValueError(f"{p!r} is not kind=rate: kinds are {', '.join(SCENARIO_KINDS)} (or none, default)")
        try:
            rate = float(value)
        except ValueError:
            raise ValueError(f"{p!r}: the rate must be a number of events per km") from None
        if not 0.0 <= rate <= MAX_RATE:
            raise ValueError(f"{p!r}: the rate must be within 0-{MAX_RATE:g} events per km")
        rates[kind] = rate
    return {k: rates[k] for k in SCENARIO_KINDS if rates.get(k, 0.0) > 0.0}


@dataclass
class ScenarioEvent:
    """One planned event and what became of it (recorded in the route's metadata)."""

    kind: str
    s: float  # [m] along the route where it happens (the conflict point, the parked car, the spawn point)
    actor: str  # the scripted actor's id
    side: int = 1  # +1 left, -1 right: the next lane (cut-in) or where a crosser or runner comes from
    status: str = "planned"  # planned -> active -> done, or skipped: <why>
    start_time: float | None = None  # [s] when its actor appeared
    end_time: float | None = None  # [s]

    def to_dict(self) -> dict:
        return asdict(self)


def plan_events(route: Route, roadmap: RoadMap, simulator: str, seed: int,
                rates: dict[str, float]) -> list[ScenarioEvent]:
    """The route's events: per kind a Poisson count at its rate, placed where the kind fits. A pure function of its
    arguments."""
    rng = np.random.default_rng([seed, SCENARIO_SALT])
    km = route.length / 1000.0
    events: list[ScenarioEvent] = []
    for kind in SCENARIO_KINDS:
        rate = rates.get(kind, 0.0)
        if rate <= 0.0 or kind not in SIMULATOR_KINDS.get(simulator, ()):
            continue
        for _ in range(int(rng.poisson(rate * km))):
            event = _place(kind, route, roadmap, rng, [e.s for e in events])
            if event is not None:
                event.actor = f"scn{len(events)}"
                events.append(event)
    return sorted(events, key=lambda e: e.s)


def _place(kind: str, route: Route, roadmap: RoadMap, rng: np.random.Generator,
           taken: list[float]) -> ScenarioEvent | None:
    lo, hi = START_MARGIN, route.length - START_MARGIN
    if hi <= lo:
        return None
    spec = KIND_SPECS[kind]
    if spec.at_light:
        return _place_at_light(kind, route, roadmap, rng, taken, lo, hi)
    return _place_mid_block(kind, spec, route, roadmap, rng, taken, lo, hi)


def _place_at_light(kind: str, route: Route, roadmap: RoadMap, rng: np.random.Generator, taken: list[float],
                    lo: float, hi: float) -> ScenarioEvent | None:
    """At the stop line of a traffic light with a crossing road for the runner, drawn among those."""
    candidates = [sig.s_stop for sig in route.signals if sig.kind == "traffic_light" and lo <= sig.s_stop <= hi
                  and all(abs(sig.s_stop - t) >= EVENT_SPACING for t in taken)]
    candidates = [s for s in candidates if _runner_path(route, roadmap, s) is not None]
    if not candidates:
        return None
    return ScenarioEvent(kind, float(candidates[int(rng.integers(len(candidates)))]), "", side=1)


def _place_mid_block(kind: str, spec: _KindSpec, route: Route, roadmap: RoadMap, rng: np.random.Generator,
                     taken: list[float], lo: float, hi: float) -> ScenarioEvent | None:
    """At a uniform draw away from other events and junctions (and beside a free lane where the kind needs one),
    up to PLACEMENT_TRIES draws; the side a coin flip unless the free lane decides it."""
    for _ in range(PLACEMENT_TRIES):
        s = float(rng.uniform(lo, hi))
        side = 1 if rng.random() < 0.5 else -1
        if any(abs(s - t) < EVENT_SPACING for t in taken):
            continue
        if _near_junction(route, s - JUNCTION_CLEARANCE, s + spec.clear_ahead):
            continue
        if spec.free_side:
            side = _free_side(route, roadmap, s)
            if side == 0:
                continue
        return ScenarioEvent(kind, round(s, 2), "", side=side)
    return None


def _near_junction(route: Route, s0: float, s1: float) -> bool:
    i0 = max(0, int(s0 / DENSE_SPACING))
    i1 = min(len(route.dense), int(s1 / DENSE_SPACING) + 1)
    return bool(route.in_junction[i0:i1].any()) or i1 >= len(route.dense)


def _frame(route: Route, s: float) -> tuple[np.ndarray, float, np.ndarray]:
    """The route point at arc length s, its heading and its left normal."""
    i = min(len(route.dense) - 2, max(0, int(round(s / DENSE_SPACING))))
    d = route.dense[i + 1] - route.dense[i]
    yaw = math.atan2(d[1], d[0])
    return route.dense[i].astype(float), yaw, np.array([-math.sin(yaw), math.cos(yaw)])


def neighbour_lane_side(roadmap: RoadMap, x: float, y: float, yaw: float) -> int:
    """+1 if the lane at (x, y) has a same-direction lane to its left, -1 to its right (left preferred, as one
    overtakes), 0 if neither."""
    lane, _ = roadmap.lane_offset(x, y, yaw)
    if lane is None or lane.in_junction or lane.count < 2:
        return 0
    return 1 if lane.index < lane.count - 1 else -1


def _free_side(route: Route, roadmap: RoadMap, s: float) -> int:
    """The side of a same-direction lane next to the route's lane over the event's stretch, 0 if there is none."""
    sides = set()
    for ds in FREE_SIDE_CHECKS:
        p, yaw, _ = _frame(route, s + ds)
        sides.add(neighbour_lane_side(roadmap, float(p[0]), float(p[1]), yaw))
    return sides.pop() if len(sides) == 1 else 0


def _runner_path(route: Route, roadmap: RoadMap, s_stop: float) -> tuple[np.ndarray, float] | None:
    """The red-light runner's path: the last RUNNER_REACH metres of a lane that enters the junction at s_stop from
    the side (60-120 degrees to the ego's approach), then straight on across the junction, where that lies on lanes.
    Returns the path (1 m points) and the arc length of its junction entry, or None."""
    stop, _, _ = _frame(route, s_stop)
    _, approach, _ = _frame(route, max(0.0, s_stop - RUNNER_APPROACH))
    candidates = []
    for lane in roadmap.lanes:
        c = lane.centre
        if lane.in_junction or len(c) < 2 or float(np.hypot(*(c[-1] - stop))) > RUNNER_LANE_REACH:
            continue
        d = c[-1] - c[-2]
        heading = math.atan2(d[1], d[0])
        if not math.radians(RUNNER_ANGLES[0]) <= abs(wrap_angle(heading - approach)) <= math.radians(RUNNER_ANGLES[1]):
            continue
        candidates.append((float(np.hypot(*(c[-1] - stop))), lane.id, lane, heading))
    for _, _, lane, heading in sorted(candidates):
        before = resample_polyline(lane.centre, DENSE_SPACING)[::-1][: int(RUNNER_REACH) + 1][::-1]
        if len(before) < RUNNER_MIN_APPROACH:
            continue
        ahead = before[-1] + np.outer(np.arange(1.0, RUNNER_REACH + 1.0), (math.cos(heading), math.sin(heading)))
        if all(roadmap.nearest_lane(float(x), float(y))[1] <= lane.width for x, y in ahead[4::5]):
            return np.concatenate([before, ahead]), float(len(before) - 1)
    return None


class ScenarioDirector:
    """Plays a route's events: starts each when the ego comes near, moves its actor, ends it when passed."""

    def __init__(self, route: Route, roadmap: RoadMap, events: list[ScenarioEvent], dt: float):
        self.route, self.roadmap, self.events, self.dt = route, roadmap, events, dt
        self._scripts: dict[str, _Script] = {}

    def update(self, t: float, ego: EgoState, s_ego: float, actors: list[Actor],
               signal_states: dict[int, str]) -> list[Actor]:
        """The scripted actors at time t (call once per tick, after the world moved)."""
        out = []
        for ev in self.events:
            if ev.status == "planned":
                self._maybe_start(ev, t, ego, s_ego, actors, signal_states)
            if ev.status != "active":
                continue
            actor = self._scripts[ev.actor].step(self.dt, ego, s_ego)
            if actor is None or math.hypot(actor.x - ego.x, actor.y - ego.y) > LEAVE_DISTANCE and (
                    ev.start_time is not None and t - ev.start_time > LEAVE_AFTER):
                ev.status, ev.end_time = "done", round(t, 3)
                del self._scripts[ev.actor]
                continue
            out.append(actor)
        return out

    def record(self) -> list[dict]:
        return [e.to_dict() for e in self.events]

    def _maybe_start(self, ev: ScenarioEvent, t: float, ego: EgoState, s_ego: float, actors: list[Actor],
                     signal_states: dict[int, str]) -> None:
        """Starts the event's script once the ego is near enough and its actor has room (else tries next tick)."""
        to_event = ev.s - (s_ego + EGO_LENGTH / 2)  # [m] from the ego's front bumper
        script = self._STARTERS[ev.kind](self, ev, ego, s_ego, to_event, signal_states)
        if script is None:
            return
        first = script.step(0.0, ego, s_ego)
        if first is None:
            ev.status = "skipped: nowhere to place it"
            return
        if any(math.hypot(a.x - first.x, a.y - first.y) < CLEARANCE for a in actors) or math.hypot(
                ego.x - first.x, ego.y - first.y) < CLEARANCE:
            give_up = KIND_SPECS[ev.kind].give_up_within
            if give_up is not None and to_event < give_up:
                ev.status = "skipped: no room to place it"
            return  # try again next tick
        self._scripts[ev.actor] = script
        ev.status, ev.start_time = "active", round(t, 3)

    # Each kind's starter: its script once the ego is near enough, else None (and a skip noted in the event's status).

    def _start_crossing(self, ev: ScenarioEvent, ego: EgoState, s_ego: float, to_event: float,
                        signal_states: dict[int, str]) -> _Script | None:
        """When the crosser, walking or riding from the kerb, reaches the lane CROSSER_LEAD before the ego."""
        route, v = self.route, ego.speed
        cls = CROSSER_CLASS[ev.kind]
        width = float(route.width[min(len(route.width) - 1, int(ev.s))])
        to_lane = SIDEWALK_OFFSET + CROSSER_SIZE[cls][1] / 2
        if to_event / max(v, ARRIVAL_MIN_SPEED) > to_lane / CROSSER_SPEED[cls] + CROSSER_LEAD or (
                to_event > CROSSER_APPEAR):
            return None
        return _Crossing(ev.actor, cls, route, ev.s, -ev.side, width)

    def _start_parked(self, ev: ScenarioEvent, ego: EgoState, s_ego: float, to_event: float,
                      signal_states: dict[int, str]) -> _Script | None:
        return None if to_event > PARKED_APPEAR else _Parked(ev.actor, self.route, ev.s)

    def _start_braker(self, ev: ScenarioEvent, ego: EgoState, s_ego: float, to_event: float,
                      signal_states: dict[int, str]) -> _Script | None:
        """Once the ego reaches the event's point: a car BRAKER_AHEAD ahead, a little slower than the ego."""
        if to_event > 0.0:
            return None
        route, v = self.route, ego.speed
        speed_limit = float(route.speed_limit[min(len(route.dense) - 1, int(s_ego + EGO_LENGTH / 2))])
        speed = max(BRAKER_MIN_SPEED, BRAKER_SHARE * max(v, speed_limit * BRAKER_LIMIT_SHARE))
        return _Braker(ev.actor, route, s_ego + BRAKER_AHEAD, speed)

    def _start_cut_in(self, ev: ScenarioEvent, ego: EgoState, s_ego: float, to_event: float,
                      signal_states: dict[int, str]) -> _Script | None:
        """Once the ego reaches the event's point: a faster car CUT_IN_BEHIND behind, in the next lane."""
        if to_event > 0.0:
            return None
        width = float(self.route.width[min(len(self.route.width) - 1, int(s_ego))])
        return _CutIn(ev.actor, self.route, s_ego - CUT_IN_BEHIND, ego.speed, ev.side * width)

    def _start_runner(self, ev: ScenarioEvent, ego: EgoState, s_ego: float, to_event: float,
                      signal_states: dict[int, str]) -> _Script | None:
        """On the ego's green within RUNNER_TRIGGER of the line: a car on the crossing road, timed to enter the
        junction RUNNER_ENTRY_DELAY after the ego would reach its stop line."""
        route, v = self.route, ego.speed
        k = next((k for k, sig in enumerate(route.signals) if abs(sig.s_stop - ev.s) < SIGNAL_MATCH), None)
        state = signal_states.get(k, "") if k is not None else ""
        if to_event > RUNNER_TRIGGER:
            return None
        if to_event < -RUNNER_MISSED:
            ev.status = "skipped: the ego crossed the line before its light showed green near it"
            return None
        if light_colour(state) != "green":
            return None  # waiting at red: the runner comes on the ego's green, when it starts off
        found = _runner_path(route, self.roadmap, ev.s)
        if found is None:
            ev.status = "skipped: no crossing road"
            return None
        path, entry = found
        t_ego = max(to_event, 0.0) / max(v, ARRIVAL_MIN_SPEED) + RUNNER_ENTRY_DELAY
        return _Runner(ev.actor, path, max(0.0, entry - RUNNER_SPEED * t_ego))

    _STARTERS = {"pedestrian_crossing": _start_crossing, "cyclist_crossing": _start_crossing,
                 "parked_vehicle": _start_parked, "sudden_braking": _start_braker, "cut_in": _start_cut_in,
                 "red_light_runner": _start_runner}


# --- scripts: one actor's motion ---------------------------------------------------------------------------------

class _Script:
    def step(self, dt: float, ego: EgoState, s_ego: float) -> Actor | None:
        raise NotImplementedError


def _on_route(route: Route, s: float, lateral: float = 0.0) -> tuple[float, float, float]:
    """World pose at arc length s (extrapolated straight past the end) shifted `lateral` metres to the left."""
    n = len(route.dense)
    if s >= (n - 1) * DENSE_SPACING:
        p, yaw, normal = _frame(route, (n - 2) * DENSE_SPACING)
        p = p + np.array([math.cos(yaw), math.sin(yaw)]) * (s - (n - 2) * DENSE_SPACING)
    else:
        i = max(0, int(s / DENSE_SPACING))
        frac = s / DENSE_SPACING - i
        p0, yaw, normal = _frame(route, i * DENSE_SPACING)
        p = p0 + (route.dense[min(i + 1, n - 1)] - route.dense[i]) * frac
    p = p + normal * lateral
    return float(p[0]), float(p[1]), yaw


class _Crossing(_Script):
    """A pedestrian or cyclist crossing the road mid-block, from the kerb on `from_side` to the other."""

    def __init__(self, actor: str, cls: str, route: Route, s: float, from_side: int, width: float):
        self.actor, self.cls = actor, cls
        p, yaw, normal = _frame(route, s)
        self.speed = CROSSER_SPEED[cls]
        start = width / 2 + SIDEWALK_OFFSET
        self.pos = p + normal * from_side * start
        self.dir = -normal * from_side
        self.left = 2 * start + width  # [m] to walk: across the lane and one more beside it
        self.yaw = math.atan2(self.dir[1], self.dir[0])

    def step(self, dt, ego, s_ego):
        if self.left <= 0.0:
            return None
        move = self.speed * dt
        self.pos = self.pos + self.dir * move
        self.left -= move
        length, width, height = CROSSER_SIZE[self.cls]
        return Actor(self.actor, self.cls, float(self.pos[0]), float(self.pos[1]), self.yaw, length, width, height,
                     self.speed)


class _Parked(_Script):
    """A car standing in the ego's lane (parked badly, or broken down)."""

    def __init__(self, actor: str, route: Route, s: float):
        self.actor = actor
        self.pose = _on_route(route, s)

    def step(self, dt, ego, s_ego):
        x, y, yaw = self.pose
        return Actor(self.actor, "car", x, y, yaw, *CAR_SIZE, 0.0)


class _Braker(_Script):
    """A car ahead in the ego's lane that brakes hard to a stop when the ego is close behind, then drives off."""

    def __init__(self, actor: str, route: Route, s: float, speed: float):
        self.actor, self.route, self.s, self.cruise = actor, route, s, speed
        self.speed = speed
        self.phase, self.hold, self.age = "cruise", 0.0, 0.0

    def step(self, dt, ego, s_ego):
        gap = self.s - CAR_SIZE[0] / 2 - (s_ego + EGO_LENGTH / 2)
        self.age += dt
        if self.phase == "cruise" and (gap < BRAKER_TRIGGER_GAP + ego.speed or self.age >= BRAKER_DELAY):
            self.phase = "brake"
        if self.phase == "brake":
            self.speed = max(0.0, self.speed - BRAKER_DECEL * dt)
            if self.speed == 0.0:
                self.phase = "hold"
        elif self.phase == "hold":
            self.hold += dt
            if self.hold >= BRAKER_HOLD:
                self.phase = "drive_off"
        elif self.phase == "drive_off":
            self.speed = min(self.cruise, self.speed + DRIVE_OFF_ACCEL * dt)
        self.s += self.speed * dt
        if self.s > self.route.length + ROUTE_OVERRUN:
            return None
        x, y, yaw = _on_route(self.route, self.s)
        return Actor(self.actor, "car", x, y, yaw, *CAR_SIZE, self.speed)


class _CutIn(_Script):
    """A car in the next lane that overtakes the ego and changes into its lane close in front, then slows."""

    def __init__(self, actor: str, route: Route, s: float, ego_speed: float, lateral: float):
        self.actor, self.route, self.s, self.lateral0 = actor, route, s, lateral
        self.speed = max(ego_speed, CUT_IN_MIN_SPEED) + CUT_IN_EXTRA_SPEED
        self.slow = max(CUT_IN_MIN_SPEED, ego_speed - CUT_IN_SLOWDOWN)
        self.change_t: float | None = None  # [s] into the lane change

    def step(self, dt, ego, s_ego):
        gap = self.s - CAR_SIZE[0] / 2 - (s_ego + EGO_LENGTH / 2)
        if self.change_t is None and gap > CUT_IN_GAP:
            self.change_t = 0.0
        lateral = self.lateral0
        if self.change_t is not None:
            self.change_t += dt
            u = min(1.0, self.change_t / CUT_IN_DURATION)
            lateral = self.lateral0 * 0.5 * (1.0 + math.cos(math.pi * u))
            self.speed = max(self.slow, self.speed - CUT_IN_EASE_DECEL * dt)  # eases off once in front
        self.s += self.speed * dt
        if self.s > self.route.length + ROUTE_OVERRUN:
            return None
        x, y, yaw = _on_route(self.route, self.s, lateral)
        if self.change_t is not None and self.change_t < CUT_IN_DURATION:
            # Heading along the lane change: its lateral speed over its speed.
            rate = -self.lateral0 * 0.5 * math.pi / CUT_IN_DURATION * math.sin(math.pi * self.change_t /
                                                                                CUT_IN_DURATION)
            yaw += math.atan2(rate, self.speed)
        return Actor(self.actor, "car", x, y, yaw, *CAR_SIZE, self.speed)


class _Runner(_Script):
    """A car on the crossing road that drives through its red light across the junction."""

    def __init__(self, actor: str, path: np.ndarray, s: float):
        self.actor, self.path, self.s = actor, path, s

    def step(self, dt, ego, s_ego):
        self.s += RUNNER_SPEED * dt
        k = int(self.s)
        if k >= len(self.path) - 1:
            return None
        d = self.path[k + 1] - self.path[k]
        x, y = self.path[k] + d * (self.s - k)
        return Actor(self.actor, "car", float(x), float(y), math.atan2(d[1], d[0]), *CAR_SIZE, RUNNER_SPEED)


def is_scripted(actor_id: str) -> bool:
    """Scripted actors' ids (backends mirror these, and leave them out of what they report)."""
    return actor_id.startswith("scn")

