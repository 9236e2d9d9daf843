"""The rule-based privileged expert (docs/design.md section 5), after InterFuser's `auto_pilot.py`.

It follows the dense route with a lateral PID on a look-ahead aim point and a longitudinal PID to a target speed,
stops for red and yellow lights, stops fully at stop signs and yields to anyone whose predicted path enters its own.
Every decision leaves a reason, which the descriptor turns into language.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from promptdrive.common.controller import (
    AIM_DISTANCE_MIN, AIM_TIME, CLIP_DELTA, MAX_THROTTLE, MIN_STOP_DISTANCE, PID, SPEED_GAINS, TURN_GAINS, aim_angle,
)
from promptdrive.common.definitions import COMMANDS, STANDING_SPEED, STOPPED_SPEED, TICK_DT, light_colour

from .geometry import polyline_headings, world_to_ego, wrap_angle
from .roadmap import RoadMap
from .routes import DENSE_SPACING, Route, RouteTracker
from .scenarios import neighbour_lane_side
from .vehicle_model import DRAG_COEFF, EGO_LENGTH, EGO_WIDTH, MAX_DECEL, ROLLING_DECEL
from .world import Actor, Control, EgoState

# Bumped when the expert drives differently for the same inputs (recorded with its preset in every log).
# 2: scenario handling (pedestrians never followed, cut-ins followed, oncoming traffic before left turns, overtakes).
# 3: a short queue behind a vehicle that stands with nothing ahead of it (a cyclist behind a parked car) is passed.
EXPERT_VERSION = 3
TURN_SPEED = 4.0  # [m/s] through junction turns
CRUISE_SPEED = 6.5  # [m/s] elsewhere, capped by the lane's limit
COMFORT_DECEL = 2.5  # [m/s^2] planned deceleration towards a stop point

# Lateral control: TURN_GAINS on the angle to the aim point AIM_DISTANCE_MIN + AIM_TIME × speed ahead, as a share
# of a right angle (InterFuser's); the waypoint controller looks ahead the same way.

# Longitudinal control: SPEED_GAINS on the speed error (clipped to CLIP_DELTA), at most MAX_THROTTLE.
STOP_TARGET = 0.05  # [m/s] a target speed under this is a stop: once STOPPED_SPEED is reached, the brake holds
SPEED_TOLERANCE = 0.05  # [m/s] above the target by more than this, the expert brakes (for the excess beyond it)
BRAKE_GAIN = 3.0  # [1/s] extra deceleration per m/s above the target speed
HARSH_DECEL = 4.0  # [m/s^2] braking harder than this is an emergency (nuPlan's comfort bound is 4.05)
STOP_CREEP_DECEL = 2.0  # [m/s^2] the last STOPPED_SPEED of a stop (then the brake holds the car)
CREEP_END_SPEED = 0.05  # [m/s] slower than this, the creep ends in the full brake

# The decision record: which constraints count as hazards, and what the reason says.
HAZARD_SPEED_MARGIN = 0.5  # [m/s] a constraint whose target is under the speed plus this is a hazard
SLOW_MARGIN = 0.5  # [m/s] a target this far under the speed means "should slow"
ACCELERATING_MARGIN = 1.0  # [m/s] further than this under the target, cruising is "accelerating"

# Cruising, signals and the goal.
ENVELOPE_TOLERANCE = 0.05  # [m/s] an envelope this close to the lane's speed is the lane's, not a turn's
STOP_LINE_MARGIN = 1.0  # [m] front bumper short of the stop line
PASSED_MARGIN = 0.5  # [m] a stop line or junction entry this far behind the front bumper is passed
SIGNAL_REACH = 60.0  # [m] lights and signs further than this ahead are not looked at yet
YELLOW_STOP_SHARE = 1.5  # of COMFORT_DECEL: a yellow that needs more to stop at is crossed
STOP_SIGN_WAIT = 1.0  # [s] standing still at a stop sign before going on
STOP_SIGN_REACH = 1.5  # [m] standing closer than this to the stop sign's line counts as stopped at it
GOAL_MARGIN = 1.0  # [m] the ego's centre stops this far short of the route's end

# Hazards: others' paths extrapolated at constant velocity against the ego's path ahead.
PREDICTION_TIMES = np.arange(0.0, 3.01, 0.5)  # [s] horizon over which others' paths are extrapolated
HAZARD_HORIZON_MIN = 10.0  # [m] of path ahead checked at least (plus EGO_LENGTH) ...
HAZARD_HORIZON_TIME = 3.0  # [s] ... or this long at the ego's speed
JUNCTION_HORIZON = 20.0  # [m] with a junction this far past the horizon, at least this much (plus EGO_LENGTH)
PEDESTRIAN_MARGIN = 0.8  # [m] added to a pedestrian's half width when it meets the path
VEHICLE_MARGIN = 0.4  # [m] added to any other's
BEHIND_FRONT = 1.0  # [m] a hit further than this behind the front bumper is beside or behind: not yielded to
ALIGNED_ANGLE = 45  # [deg] another heading within this of the path goes our way (followed)
MIN_ARRIVAL_SPEED = 1.0  # [m/s] the ego's time to a shared point is taken at least at this speed
YIELD_TIME_MARGIN = 2.0  # [s] yield when another reaches a shared point no later than this after the ego
STOP_GAP_VEHICLE = 3.0  # [m] bumper gap kept behind a vehicle in the path
STOP_GAP_PEDESTRIAN = 4.0  # [m]
ONCOMING_REACH = 45.0  # [m] oncoming vehicles this close make a left turn wait at the junction's entry
ONCOMING_CENTRE = 8  # [m] (dense points) past the junction's entry, where oncoming traffic is measured to
ONCOMING_MIN_SPEED = 1.0  # [m/s] slower ones are not coming
ONCOMING_ANGLE = 135  # [deg] headings at least this far from the ego's at the entry come the other way

# Deadlocks and overtakes.
DEADLOCK_WAIT = 5.0  # [s] standing behind a vehicle that stands too, with nothing ahead of it, is a deadlock
SIGNAL_QUEUE_REACH = 30.0  # [m] a light or sign within this past the blocker (or the queue's head) holds the queue
QUEUE_WAIT = 20.0  # [s] the head of a queue standing this long with nothing ahead of it (no light, no one) is stuck
QUEUE_PASS = 3  # vehicles passed at most in one overtake (a longer queue is traffic: waited in)
QUEUE_GAP = 15.0  # [m] centre to centre: closer in line ahead than this, a vehicle queues behind the other
QUEUE_LATERAL = 2.0  # [m] centre off the line ahead by less than this: in the queue
OVERTAKE_RAMP = 8.0  # [m] of travel over which the ego moves into the next lane (and as much to return)
OVERTAKE_CLEAR = 6.0  # [m] past the blocker's front before the ego returns to its lane
OVERTAKE_LOOK_BACK = 35.0  # [m] of the next lane behind the ego that must be free of traffic to pull out
COMING_SPEED = 0.5  # [m/s] slower than this, a vehicle behind the ego is not coming up the next lane
LANE_FREE_MARGIN = 0.5  # [m] between the ego's box in the next lane and another's for the lane to be free
OVERTAKE_SPEED = 6.0  # [m/s] at most while passing


@dataclass(frozen=True)
class ExpertTraits:
    """How a preset drives beyond its fields. Not fields: the preset's fields are in every log's metadata, so a
    new one would change the logs' bytes; a preset's traits follow from its name (PRESET_TRAITS)."""

    precise_progress: bool = True  # progress to the centimetre (else whole dense points: distances in 1 m steps)
    planned_braking: bool = True  # brake at what a stop ahead needs, jerk-bounded (else for the speed excess)
    creep_stop: bool = True  # the last STOPPED_SPEED of a stop at STOP_CREEP_DECEL (else the full brake at once)


CAREFUL_TRAITS = ExpertTraits()
PRESET_TRAITS = {"paper": ExpertTraits(False, False, False)}  # by preset name; any other: CAREFUL_TRAITS


@dataclass(frozen=True)
class ExpertConfig:
    """How the expert drives. `careful` (the default): up to a share of the lane's limit, curve speeds from the
    route's curvature, stops tracked at the planned deceleration with bounded jerk, braking past HARSH_DECEL only
    as a logged emergency. `paper`: InterFuser's auto-pilot as the paper's CARLA expert drove (6.5 m/s, 4 m/s in
    turns)."""

    name: str = "careful"
    cruise_speed: float | None = None  # [m/s] a fixed cruise speed (capped by the limit); None: limit_share
    limit_share: float = 0.85  # of the lane's speed limit
    turn_speed: float | None = None  # [m/s] a fixed speed in junction turns; None: from the curvature
    max_lateral_accel: float = 2.0  # [m/s^2] in curves (nuPlan's comfort bound is 4.89)
    brake_gain: float = 1.5  # [1/s] extra deceleration per m/s above the speed envelope
    max_jerk: float = 6.0  # [m/s^3] how fast the braking may grow outside emergencies (nuPlan: 8.37)
    start_decel: float = 1.5  # [m/s^2] a stop ahead that needs this much starts the braking (then held constant)
    curvature_window: float = 4.0  # [m] half-window over which the route's heading change gives its curvature

    @property
    def traits(self) -> ExpertTraits:
        return PRESET_TRAITS.get(self.name, CAREFUL_TRAITS)

    def to_dict(self) -> dict:
        """The preset and the expert's code version, as the route metadata records them."""
        return {**self.__dict__, "version": EXPERT_VERSION}


EXPERT_PRESETS = {
    "careful": ExpertConfig(),
    "paper": ExpertConfig("paper", cruise_speed=CRUISE_SPEED, turn_speed=TURN_SPEED),
}


@dataclass
class ExpertDecision:
    """What the expert did at one tick and why (recorded with each frame)."""

    control: Control
    target_speed: float  # [m/s]
    reason: str
    hazard_vehicle: bool = False
    hazard_pedestrian: bool = False
    hazard_red_light: bool = False
    hazard_stop_sign: bool = False
    should_slow: bool = False
    should_brake: bool = False
    blocker_id: str = ""  # the actor the expert yields to or follows
    aim: tuple[float, float] = (0.0, 0.0)  # [m] aim point in the ego frame
    cause: str = "lane"  # what bounds the target speed: one of definitions.CAUSES
    cause_distance: float | None = None  # [m] front bumper to where that cause applies (None for the lane)
    emergency: bool = False  # braking harder than HARSH_DECEL because a constraint left no comfortable stop


@dataclass
class _Constraint:
    target: float  # [m/s]
    reason: str
    kind: str = ""  # hazard class: cruise, red_light, stop_sign, vehicle, pedestrian, goal
    actor: str = ""
    cause: str = "lane"  # one of definitions.CAUSES
    distance: float | None = None  # [m] from the front bumper
    stop_in: float | None = None  # [m] the distance the target speed was planned over (to end_speed)
    end_speed: float = 0.0  # [m/s]

    def required_decel(self, v: float) -> float:
        """[m/s^2] the deceleration that reaches end_speed within stop_in from speed v (0 without a distance)."""
        if self.stop_in is None or v <= self.end_speed:
            return 0.0
        return (v * v - self.end_speed ** 2) / (2.0 * max(self.stop_in, MIN_STOP_DISTANCE))


@dataclass
class Expert:
    """Drives one route. Call `act` once per tick with the ego state, nearby actors and the signal states."""

    route: Route
    dt: float = TICK_DT  # [s]
    config: ExpertConfig = field(default_factory=ExpertConfig)
    roadmap: RoadMap | None = None  # to find the next lane when a deadlock needs an overtake (none: wait)
    tracker: RouteTracker = field(init=False)

    def __post_init__(self) -> None:
        self.tracker = RouteTracker(self.route)
        self.route_headings = polyline_headings(self.route.dense)
        self.turn_pid = PID(*TURN_GAINS)
        self.speed_pid = PID(*SPEED_GAINS)
        self.stopped_time = 0.0  # [s] standing still
        self.cleared_stop_signs: set[int] = set()
        self.seen_yellow: set[int] = set()  # lights whose yellow phase the expert has decided on
        self.go_on_yellow: set[int] = set()  # ... and decided to cross
        # For every dense point, the index of the next point inside a turning junction (len(dense) if none).
        n = len(self.route.dense)
        turning = np.isin(self.route.command, (COMMANDS["left"], COMMANDS["right"])) & self.route.in_junction
        self.next_turn = np.minimum.accumulate(np.where(turning, np.arange(n), n)[::-1])[::-1]
        # For every dense point inside a junction, the index where that junction starts (-1 outside junctions).
        inside = self.route.in_junction
        starts = np.where(inside & ~np.concatenate([[False], inside[:-1]]), np.arange(n), -1)
        self.junction_start = np.where(inside, np.maximum.accumulate(starts), -1)
        self.last_brake = 0.0
        d = np.gradient(self.route.dense, axis=0) if n > 1 else np.array([[1.0, 0.0]])
        self.normals = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1), 1e-9)[:, None]
        self.standing_since: dict[str, float] = {}  # actor id -> time it has stood still since
        self.time = 0.0
        self.overtake: _Overtake | None = None
        self.rollout = False  # a twin predicting the plan (twin()): it follows an overtake, never decides one
        self.events: list[dict] = []  # deadlocks and how they were resolved (the log's route metadata)
        if self.config.turn_speed is None:
            self.lane_speed, self.envelope, self.envelope_origin, self.curve_sign = self._speed_profile()

    def _speed_profile(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The lane's speed at every dense point, and the careful expert's speed envelope along the route: the
        lane's speed or the curve's speed sqrt(a_lat / curvature), whichever is lower, and what COMFORT_DECEL allows
        before every lower speed ahead (a backward pass); with the index each bound comes from and the side the
        route curves to there (+1 left, -1 right)."""
        cfg, route = self.config, self.route
        n = len(route.dense)
        w = max(1, int(round(cfg.curvature_window / DENSE_SPACING)))
        idx = np.arange(n)
        lo, hi = np.maximum(idx - w, 0), np.minimum(idx + w, n - 1)
        turn = np.array([wrap_angle(a) for a in self.route_headings[hi] - self.route_headings[lo]])
        curvature = np.abs(turn) / np.maximum((hi - lo) * DENSE_SPACING, DENSE_SPACING)
        lane = route.speed_limit * cfg.limit_share if cfg.cruise_speed is None else np.minimum(
            route.speed_limit, cfg.cruise_speed)
        curve = np.sqrt(cfg.max_lateral_accel / np.maximum(curvature, 1e-6))
        bound = np.minimum(lane, curve)
        envelope, origin = bound.copy(), idx.copy()
        for j in range(n - 2, -1, -1):
            reach = math.sqrt(envelope[j + 1] ** 2 + 2.0 * COMFORT_DECEL * DENSE_SPACING)
            if reach < envelope[j]:
                envelope[j], origin[j] = reach, origin[j + 1]
        return lane, envelope, origin, np.sign(turn)

    def twin(self) -> "Expert":
        """A copy that can act ahead without changing this one (the expert's rollouts of DAgger mining): the route,
        the roadmap, the config and the route's arrays shared, the state that act() changes copied."""
        import copy

        twin = copy.copy(self)
        twin.rollout = True
        memo = {id(self.route): self.route, id(self.config): self.config}
        if self.roadmap is not None:
            memo[id(self.roadmap)] = self.roadmap
        for name, value in vars(self).items():
            if not isinstance(value, (np.ndarray, int, float, str, bool, type(None), Route, RoadMap, ExpertConfig)):
                setattr(twin, name, copy.deepcopy(value, memo))
        return twin

    def act(self, ego: EgoState, actors: list[Actor], signal_states: dict[int, str]) -> ExpertDecision:
        """`signal_states` maps an index of `route.signals` to its current link state (SUMO characters)."""
        i, s, frac = self._progress(ego, actors)
        steer, aim = self._steer(i, ego)
        constraints = self._constraints(i, s, frac, ego, actors, signal_states)
        binding = min(constraints, key=lambda c: c.target)
        # A deadlock is resolved by the expert once it stands: a rollout deciding it ahead of time plans a pass
        # that starts wherever the car then is, and a car that follows such plans creeps up to the blocker,
        # too close to pull out (the controller's ceiling, docs/evaluation.md).
        if self.overtake is None and binding.cause == "follow" and ego.speed < STANDING_SPEED and not self.rollout:
            self._resolve_deadlock(i, ego, actors, binding, constraints)
        target = max(0.0, binding.target)
        throttle, brake, emergency = self._longitudinal(ego.speed, target, constraints)
        return self._decision(i, ego.speed, Control(steer, throttle, brake), target, aim, binding, constraints,
                              emergency)

    # --- the steps of a tick ------------------------------------------------------------------------------------

    def _progress(self, ego: EgoState, actors: list[Actor]) -> tuple[int, float, float]:
        """Advances the tracker, the clock and the standing timers, and ends an overtake that is done. Returns the
        dense index, the arc length s [m] and the offset frac [m] of the ego past that dense point."""
        i = self.tracker.update(ego.x, ego.y)
        # Careful: progress to the centimetre (the dense index alone moves distances in 1 m steps, and the
        # deceleration a stop needs with them).
        frac = self.tracker.offset(ego.x, ego.y) if self.config.traits.precise_progress else 0.0
        s = i * DENSE_SPACING + frac
        self.time += self.dt
        self.stopped_time = self.stopped_time + self.dt if ego.speed < STANDING_SPEED else 0.0
        for a in actors:
            if a.speed < STANDING_SPEED:
                self.standing_since.setdefault(a.id, self.time)
            else:
                self.standing_since.pop(a.id, None)
        if self.overtake is not None and s > self.overtake.end:
            self.overtake = None
        return i, s, frac

    def _steer(self, i: int, ego: EgoState) -> tuple[float, np.ndarray]:
        """Lateral: PID on the angle to the aim point (shifted into the next lane while overtaking). Returns the
        steer and the aim point in the ego frame."""
        route = self.route
        aim_dist = AIM_DISTANCE_MIN + AIM_TIME * ego.speed
        aim_idx = min(len(route.dense) - 1, i + int(round(aim_dist / DENSE_SPACING)))
        aim_point = route.dense[aim_idx] + self.normals[aim_idx] * self._lateral(aim_idx)
        aim = world_to_ego(aim_point, ego.x, ego.y, ego.yaw)[0]
        return float(np.clip(self.turn_pid.step(aim_angle(aim)), -1.0, 1.0)), aim

    def _constraints(self, i: int, s: float, frac: float, ego: EgoState, actors: list[Actor],
                     signal_states: dict[int, str]) -> list[_Constraint]:
        """Every speed bound of this tick: the lane, signals, hazards, the goal and an overtake under way."""
        v = ego.speed
        constraints = [self._cruise(i, v)]
        constraints += self._signals(s, v, signal_states)
        constraints += self._hazards(i, ego, actors, frac)
        constraints.append(self._goal(s))
        if self.overtake is not None:
            constraints.append(_Constraint(OVERTAKE_SPEED, f"overtaking {self.overtake.noun}", "cruise",
                                           self.overtake.blocker, cause="overtake"))
        return constraints

    def _longitudinal(self, v: float, target: float, constraints: list[_Constraint]) -> tuple[float, float, bool]:
        """Throttle PID on the clipped speed error; brake when over the target (or a stop ahead needs it). Returns
        throttle, brake and whether the braking is an emergency."""
        delta = float(np.clip(target - v, 0.0, CLIP_DELTA))
        throttle = float(np.clip(self.speed_pid.step(delta), 0.0, MAX_THROTTLE))
        brake, emergency = 0.0, False
        traits = self.config.traits
        if target < STOP_TARGET and v < STOPPED_SPEED:
            throttle, brake = 0.0, self._hold_brake(v)
        elif not traits.planned_braking:
            if v > target + SPEED_TOLERANCE:
                throttle, brake = 0.0, self._excess_brake(v, target)
        else:
            needed = max(c.required_decel(v) for c in constraints)
            if v > target + SPEED_TOLERANCE or needed >= self.config.start_decel:
                throttle = 0.0
                brake, emergency = self._planned_brake(v, target, needed)
        self.last_brake = brake
        return throttle, brake, emergency

    def _hold_brake(self, v: float) -> float:
        """Standing or all but: hold still (careful: the last of a stop at a comfortable deceleration first)."""
        if self.config.traits.creep_stop and v > CREEP_END_SPEED:
            return STOP_CREEP_DECEL / MAX_DECEL
        return 1.0

    @staticmethod
    def _excess_brake(v: float, target: float) -> float:
        """Paper: the planned comfortable deceleration plus a correction for being above the target."""
        return float(np.clip((COMFORT_DECEL + BRAKE_GAIN * (v - target)) / MAX_DECEL, 0.0, 1.0))

    def _planned_brake(self, v: float, target: float, needed: float) -> tuple[float, bool]:
        """Careful: brake as soon as a stop ahead needs start_decel, at the deceleration it needs (constant from
        there on), or above the envelope, plus a correction for the excess; its growth bounded by max_jerk unless a
        stop needs more than HARSH_DECEL (an emergency, logged). Returns the brake and whether it is an emergency."""
        decel = needed + self.config.brake_gain * max(0.0, v - target - SPEED_TOLERANCE)
        emergency = decel > HARSH_DECEL
        resistance = ROLLING_DECEL + DRAG_COEFF * v * v  # the car slows by this much without braking
        wanted = float(np.clip((decel - resistance) / MAX_DECEL, 0.0, 1.0))
        step = self.config.max_jerk * self.dt / MAX_DECEL
        brake = wanted if emergency or wanted <= self.last_brake else min(wanted, self.last_brake + step)
        return brake, emergency

    def _decision(self, i: int, v: float, control: Control, target: float, aim: np.ndarray, binding: _Constraint,
                  constraints: list[_Constraint], emergency: bool) -> ExpertDecision:
        """The tick's record: the control, the binding constraint's reason and cause, and the hazards near."""
        cruise = self.config.cruise_speed or float(self.route.speed_limit[i]) * self.config.limit_share
        kinds = {c.kind for c in constraints if c.target < v + HAZARD_SPEED_MARGIN and c.target < cruise}
        reason = binding.reason if binding.kind != "cruise" else _cruise_reason(v, target, binding.reason)
        if emergency:
            reason = f"emergency braking: {reason}"
        return ExpertDecision(
            control=control,
            target_speed=target,
            reason=reason,
            hazard_vehicle="vehicle" in kinds,
            hazard_pedestrian="pedestrian" in kinds,
            hazard_red_light="red_light" in kinds,
            hazard_stop_sign="stop_sign" in kinds,
            should_slow=target < v - SLOW_MARGIN,
            should_brake=control.brake > 0.0,
            blocker_id=binding.actor,
            aim=(float(aim[0]), float(aim[1])),
            cause=binding.cause,
            cause_distance=binding.distance,
            emergency=emergency,
        )

    # --- constraints: each gives a speed the expert should not exceed now, with the reason ------------------

    def _cruise(self, i: int, v: float) -> _Constraint:
        if self.config.turn_speed is None:  # careful: the precomputed envelope of limits and curves
            target = float(self.envelope[i])
            j = int(self.envelope_origin[i])
            if j == i or target >= float(self.lane_speed[i]) - ENVELOPE_TOLERANCE or self.curve_sign[j] == 0:
                return _Constraint(target, "following the lane", "cruise", cause="lane")
            name = "left" if self.curve_sign[j] > 0 else "right"
            return _Constraint(target, f"slowing for the {name} turn", "cruise", cause=f"turn_{name}",
                               distance=max((j - i) * DENSE_SPACING - EGO_LENGTH / 2, 0.0))
        route = self.route
        target, reason = min(self.config.cruise_speed, float(route.speed_limit[i])), "following the lane"
        cause, distance = "lane", None
        # Slow down ahead of a turn so that it is entered at the turn speed.
        j = int(self.next_turn[i])
        if j < len(route.dense):
            t = _stop_speed((j - i) * DENSE_SPACING, self.config.turn_speed)
            if t < target:
                name = "left" if route.command[j] == COMMANDS["left"] else "right"
                target, reason = t, f"slowing for the {name} turn"
                cause, distance = f"turn_{name}", max((j - i) * DENSE_SPACING - EGO_LENGTH / 2, 0.0)
        return _Constraint(target, reason, "cruise", cause=cause, distance=distance)

    def _signals(self, s: float, v: float, states: dict[int, str]) -> list[_Constraint]:
        out = []
        front = s + EGO_LENGTH / 2
        for k, sig in enumerate(self.route.signals):
            gap = sig.s_stop - STOP_LINE_MARGIN - front
            if sig.s_stop < front - PASSED_MARGIN or gap > SIGNAL_REACH:
                continue  # passed, or too far to matter
            if sig.kind == "traffic_light":
                colour = light_colour(states.get(k, "G"))
                if colour not in ("red", "yellow"):
                    self.seen_yellow.discard(k)  # a new cycle: decide afresh at its yellow
                    self.go_on_yellow.discard(k)
                    continue
                # At the first sight of yellow, decide once: go on if a comfortable stop is no longer possible.
                if colour == "yellow" and k not in self.seen_yellow:
                    self.seen_yellow.add(k)
                    if v * v / (2 * max(gap, MIN_STOP_DISTANCE)) > YELLOW_STOP_SHARE * COMFORT_DECEL:
                        self.go_on_yellow.add(k)
                if k in self.go_on_yellow:
                    continue
                out.append(_Constraint(_stop_speed(gap, 0.0), f"braking: {colour} light in {max(gap, 0):.0f} m",
                                       "red_light", cause=f"{colour}_light", distance=max(gap, 0.0), stop_in=gap))
            elif sig.kind == "stop_sign" and k not in self.cleared_stop_signs:
                if gap < STOP_SIGN_REACH and self.stopped_time >= STOP_SIGN_WAIT:
                    self.cleared_stop_signs.add(k)
                    continue
                out.append(_Constraint(_stop_speed(gap, 0.0), f"stopping at a stop sign in {max(gap, 0):.0f} m",
                                       "stop_sign", cause="stop_sign", distance=max(gap, 0.0), stop_in=gap))
        return out

    def _goal(self, s: float) -> _Constraint:
        goal_gap = self.route.length - s
        return _Constraint(_stop_speed(goal_gap - GOAL_MARGIN, 0.0), "stopping at the goal", "goal", cause="goal",
                           distance=max(goal_gap - EGO_LENGTH / 2, 0.0), stop_in=goal_gap - GOAL_MARGIN)

    def _hazards(self, i: int, ego: EgoState, actors: list[Actor], frac: float = 0.0) -> list[_Constraint]:
        if not actors:
            return []
        return self._path_hazards(i, ego, actors, frac) + self._oncoming(i, ego, actors, frac)

    def _hazard_path(self, i: int, v: float) -> np.ndarray:
        """The ego's path ahead that others must keep out of (shifted while overtaking): dense points (P, 2)."""
        route = self.route
        horizon = max(HAZARD_HORIZON_MIN, HAZARD_HORIZON_TIME * v) + EGO_LENGTH
        if route.in_junction[i : i + int(horizon + JUNCTION_HORIZON)].any():
            horizon = max(horizon, JUNCTION_HORIZON + EGO_LENGTH)  # crossing traffic matters earlier near junctions
        path = route.dense[i : i + int(horizon / DENSE_SPACING) + 1]
        if len(path) >= 2 and self.overtake is not None:
            k = np.arange(i, i + len(path))
            path = path + self.normals[k] * np.array([self._lateral(j) for j in k])[:, None]
        return path

    def _path_hazards(self, i: int, ego: EgoState, actors: list[Actor], frac: float) -> list[_Constraint]:
        """Anyone whose box, extrapolated at constant velocity, enters the ego's path ahead."""
        path = self._hazard_path(i, ego.speed)
        if len(path) < 2:
            return []
        route_yaw = math.atan2(path[-1, 1] - path[0, 1], path[-1, 0] - path[0, 0])
        lo, hi = path.min(axis=0), path.max(axis=0)
        # Cheap rejection: actors that cannot reach the path's bounding box within the prediction horizon.
        near = []
        for a in actors:
            travel = a.speed * PREDICTION_TIMES[-1] + a.length / 2 + EGO_WIDTH
            if a.cls != "static" and lo[0] - travel < a.x < hi[0] + travel and lo[1] - travel < a.y < hi[1] + travel:
                near.append(a)
        if not near:
            return []
        # Predicted centres over the horizon, with the front and rear points of each box: (A, 3, T, 2).
        t = PREDICTION_TIMES
        state = np.array([(a.x, a.y, a.vx, a.vy, math.cos(a.yaw) * a.length / 2, math.sin(a.yaw) * a.length / 2,
                           a.width / 2 + (PEDESTRIAN_MARGIN if a.cls == "pedestrian" else VEHICLE_MARGIN))
                          for a in near])
        centres = state[:, None, 0:2] + state[:, None, 2:4] * t[None, :, None]
        pts = np.stack([centres, centres + state[:, None, 4:6], centres - state[:, None, 4:6]], axis=1)
        d2 = ((pts[:, :, :, None, :] - path[None, None, None, :, :]) ** 2).sum(axis=-1)  # (A, 3, T, P)
        reach = EGO_WIDTH / 2 + state[:, 6]
        hits = d2 < (reach * reach)[:, None, None, None]
        out = []
        for a, hit in zip(near, hits):
            if hit.any():
                c = self._hazard(i, ego.speed, frac, a, hit, route_yaw)
                if c is not None:
                    out.append(c)
        return out

    def _hazard(self, i: int, v: float, frac: float, a: Actor, hit: np.ndarray, route_yaw: float) -> _Constraint | None:
        """The constraint of one actor predicted in the path (`hit`: (3, T, P) box points against path points): a
        vehicle going our way is followed, others are yielded to; None when the ego is past the shared point first."""
        route = self.route
        pedestrian = a.cls == "pedestrian"
        _, hit_t, hit_p = np.nonzero(hit)
        j = int(hit_p.min())  # nearest path point touched
        t_actor = float(PREDICTION_TIMES[hit_t[hit_p == j].min()])
        dist = j * DENSE_SPACING - frac - EGO_LENGTH / 2  # [m] from the ego's front bumper
        if dist < -BEHIND_FRONT:
            return None  # beside or behind the front bumper: not ours to yield to
        aligned = abs(wrap_angle(a.yaw - route_yaw)) < math.radians(ALIGNED_ANGLE)
        t_ego = max(dist, 0.0) / max(v, MIN_ARRIVAL_SPEED)
        if t_actor > 0 and not aligned and t_actor > t_ego + YIELD_TIME_MARGIN:
            return None  # the ego is well past the shared point before the other arrives
        gap = STOP_GAP_PEDESTRIAN if pedestrian else STOP_GAP_VEHICLE
        # A vehicle going our way is followed at its speed, one already in the path or one cutting into it;
        # a pedestrian is never followed: the ego stops for them, wherever they walk.
        follow = aligned and not pedestrian
        lead_speed = max(0.0, a.speed * math.cos(wrap_angle(a.yaw - route_yaw))) if follow else 0.0
        target = _stop_speed(dist - gap, lead_speed)
        stop_in, end_speed = dist - gap, lead_speed
        # Yield to crossing traffic at the junction's entry, not inside it where the ego would block the other.
        entry = int(self.junction_start[min(i + j, len(route.dense) - 1)])
        if not aligned and entry > 0 and not route.in_junction[min(i + int(EGO_LENGTH / 2), len(route.dense) - 1)]:
            to_entry = (entry - i) * DENSE_SPACING - frac - EGO_LENGTH / 2 - STOP_LINE_MARGIN
            if to_entry > -PASSED_MARGIN and _stop_speed(to_entry, 0.0) < target:
                target, stop_in, end_speed = _stop_speed(to_entry, 0.0), to_entry, 0.0
        noun = _noun(a)
        if follow and t_actor == 0:
            reason = f"following {noun} {max(dist, 0):.0f} m ahead"
        elif follow:
            reason = f"letting {noun} cut in {max(dist, 0):.0f} m ahead"
        elif pedestrian:
            reason = f"yielding to {noun} {max(dist, 0):.0f} m ahead"
        else:
            reason = f"yielding to {noun} crossing the path {max(dist, 0):.0f} m ahead"
        return _Constraint(target, reason, "pedestrian" if pedestrian else "vehicle", a.id,
                           cause="follow" if follow else "yield", distance=max(dist, 0.0), stop_in=stop_in,
                           end_speed=end_speed)

    def _oncoming(self, i: int, ego: EgoState, actors: list[Actor], frac: float) -> list[_Constraint]:
        """Before an unprotected left turn, wait at the junction's entry for oncoming vehicles: they may turn
        into the same exit, which a straight-line prediction does not foresee."""
        route = self.route
        j = int(self.next_turn[i])
        if j >= len(route.dense) or route.command[j] != COMMANDS["left"]:
            return []
        entry = int(self.junction_start[j])
        to_entry = (entry - i) * DENSE_SPACING - frac - EGO_LENGTH / 2 - STOP_LINE_MARGIN
        if to_entry < -PASSED_MARGIN or to_entry > ONCOMING_REACH:
            return []  # inside the junction already (clear it), or too far to matter yet
        heading = float(self.route_headings[entry])
        centre = route.dense[min(entry + ONCOMING_CENTRE, len(route.dense) - 1)]
        out = []
        for a in actors:
            if a.cls == "pedestrian" or a.speed < ONCOMING_MIN_SPEED:
                continue
            if abs(wrap_angle(a.yaw - heading)) < math.radians(ONCOMING_ANGLE):
                continue  # not coming the other way
            to_centre = centre - (a.x, a.y)
            dist = float(np.hypot(*to_centre))
            if dist > ONCOMING_REACH or to_centre @ (a.vx, a.vy) <= 0.0:
                continue  # far, or past the junction already
            out.append(_Constraint(_stop_speed(to_entry, 0.0), f"yielding to {_noun(a)} coming the other way",
                                   "vehicle", a.id, cause="yield", distance=max(to_entry, 0.0), stop_in=to_entry))
        return out

    # --- deadlocks --------------------------------------------------------------------------------------------

    def _lateral(self, k: int) -> float:
        """[m] the planned shift of dense point k to the left (an overtake), 0 when none."""
        return 0.0 if self.overtake is None else self.overtake.lateral(k * DENSE_SPACING)

    def _resolve_deadlock(self, i: int, ego: EgoState, actors: list[Actor], binding: _Constraint,
                          constraints: list[_Constraint]) -> None:
        """Standing behind a vehicle that has stood for DEADLOCK_WAIT with nothing ahead of it that it waits for
        (a queue at a light, a crossing): pull out into the next lane when it is free, else keep waiting. A queue
        of up to QUEUE_PASS standing vehicles whose head has stood QUEUE_WAIT with nothing ahead of it (a cyclist
        behind a parked car, which SUMO's cyclists never pass) is passed whole, the same way."""
        blocker = next((a for a in actors if a.id == binding.actor), None)
        if blocker is None or self._stood(blocker) < DEADLOCK_WAIT:
            return
        route = self.route
        gap = binding.distance or 0.0  # [m] front bumper to the blocker's rear
        blocker_s = i * DENSE_SPACING + gap + EGO_LENGTH / 2 + blocker.length / 2
        signals = [c.distance for c in constraints if c.kind in ("red_light", "stop_sign") and c.distance is not None]
        if any(d < gap + SIGNAL_QUEUE_REACH for d in signals):
            return  # a queue at a light or a sign (checked first: this runs every tick the ego stands behind someone)
        queue = self._queue(blocker, actors)
        if queue is None:
            return  # a queue that moves, or is too long to pass
        head = queue[-1]
        head_s = blocker_s + (head.x - blocker.x) * math.cos(blocker.yaw) + (head.y - blocker.y) * math.sin(blocker.yaw)
        if len(queue) > 1 and self._stood(head) < QUEUE_WAIT:
            return  # the queue's head may yet go on
        if any(d < gap + (head_s - blocker_s) + SIGNAL_QUEUE_REACH for d in signals):
            return  # a longer queue at a light or a sign
        end = head_s + head.length / 2 + OVERTAKE_CLEAR + EGO_LENGTH
        stretch = range(i, min(len(route.dense), int(end + OVERTAKE_RAMP) + 1))
        if route.in_junction[list(stretch)].any() or int(end + OVERTAKE_RAMP) >= len(route.dense):
            self._note("deadlock", blocker, "waiting: a junction or the goal is too close to pass")
            return
        side = 0 if self.roadmap is None else neighbour_lane_side(self.roadmap, ego.x, ego.y, ego.yaw)
        if side == 0:
            self._note("deadlock", blocker, "waiting: no lane to pass in")
            return
        width = float(route.width[i])
        plan = _Overtake(blocker.id, _noun(blocker) if len(queue) == 1 else f"a queue of {len(queue)} behind "
                         f"{_noun(head)}", i * DENSE_SPACING, end, side * width)
        lo, hi = max(0, i - int(OVERTAKE_LOOK_BACK)), min(len(route.dense) - 1, int(end + OVERTAKE_RAMP))
        lane = route.dense[lo : hi + 1] + self.normals[lo : hi + 1] * (side * width)
        heading = (math.cos(ego.yaw), math.sin(ego.yaw))
        for a in actors:
            if a.id == blocker.id:
                continue  # the rest of a queue must be clear of the next lane too: its chain may drift towards it
            if a.speed < COMING_SPEED and (a.x - ego.x) * heading[0] + (a.y - ego.y) * heading[1] < -EGO_LENGTH / 2:
                continue  # standing behind (queued behind the ego, waiting at the junction): not coming
            if (((lane - (a.x, a.y)) ** 2).sum(axis=1) < (width / 2 + a.width / 2 + LANE_FREE_MARGIN) ** 2).any():
                self._note("deadlock", blocker, "waiting: the next lane is not free")
                return
        self.overtake = plan
        self._note("deadlock", blocker, f"overtaking on the {'left' if side > 0 else 'right'}", force=True)

    def _stood(self, actor: Actor) -> float:
        """[s] how long `actor` has stood still (0 while it moves)."""
        return self.time - self.standing_since.get(actor.id, self.time)

    def _queue(self, blocker: Actor, actors: list[Actor]) -> list[Actor] | None:
        """The blocker and the standing vehicles in line ahead of it, nearest first, up to the first with no one
        ahead (the head); None when one in line moves or has not stood DEADLOCK_WAIT, or the line is longer than
        QUEUE_PASS."""
        queue, ids = [blocker], {blocker.id}
        while True:
            last = queue[-1]
            c, s = math.cos(last.yaw), math.sin(last.yaw)
            in_line = []
            for a in actors:
                along, across = (a.x - last.x) * c + (a.y - last.y) * s, -(a.x - last.x) * s + (a.y - last.y) * c
                if a.id not in ids and 0.0 < along < QUEUE_GAP and abs(across) < QUEUE_LATERAL:
                    in_line.append((along, a))
            if not in_line:
                return queue
            nxt = min(in_line, key=lambda t: t[0])[1]
            if nxt.cls in ("pedestrian", "static") or self._stood(nxt) < DEADLOCK_WAIT or len(queue) == QUEUE_PASS:
                return None
            queue.append(nxt)
            ids.add(nxt.id)

    def _note(self, kind: str, blocker: Actor, resolution: str, force: bool = False) -> None:
        last = self.events[-1] if self.events else None
        if force or last is None or last["actor"] != blocker.id or last["resolution"] != resolution:
            self.events.append({"kind": kind, "time": round(self.time, 3), "actor": blocker.id,
                                "resolution": resolution})


@dataclass(frozen=True)
class _Overtake:
    """A planned pass of a standing vehicle: the shift to the left (negative: right) along the route."""

    blocker: str
    noun: str
    start: float  # [m] along the route where the ego pulls out
    clear: float  # [m] where it starts back into its lane
    shift: float  # [m]

    @property
    def end(self) -> float:
        return self.clear + OVERTAKE_RAMP

    def lateral(self, s: float) -> float:
        u = min(1.0, max(0.0, (s - self.start) / OVERTAKE_RAMP)) if s < self.clear else max(
            0.0, 1.0 - (s - self.clear) / OVERTAKE_RAMP)
        return self.shift * 0.5 * (1.0 - math.cos(math.pi * u))


def _noun(a: Actor) -> str:
    return {"pedestrian": "a pedestrian", "bicycle": "a cyclist"}.get(a.cls, f"a {a.cls}")


def _stop_speed(distance: float, end_speed: float) -> float:
    """Largest speed from which COMFORT_DECEL reaches `end_speed` within `distance` metres."""
    return math.sqrt(max(0.0, end_speed * end_speed + 2.0 * COMFORT_DECEL * max(distance, 0.0)))


def _cruise_reason(v: float, target: float, lane_reason: str) -> str:
    if lane_reason.startswith("slowing"):
        return lane_reason
    if v < target - ACCELERATING_MARGIN:
        return f"accelerating to {target:.1f} m/s"
    return f"cruising at {target:.1f} m/s"
