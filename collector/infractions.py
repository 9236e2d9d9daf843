"""The infraction monitor: CARLA leaderboard 1.0 definitions and penalties (docs/design.md section 6).

It judges one route from what the backend reports, whoever drives the ego, so the evaluator reuses it as is.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from .geometry import box_corners, boxes_overlap, polyline_headings, wrap_angle
from .roadmap import RoadMap
from promptdrive.common.definitions import COMMANDS, INFRACTION_KINDS, INFRACTIONS, STANDING_SPEED
from .routes import DENSE_SPACING, STOP_ZONE, Route, RouteTracker
from .vehicle_model import EGO_LENGTH, EGO_WIDTH
from .world import Actor, EgoState

# Penalty factors of the infraction score (IP), per infraction, and the kinds that end a route as failed (RC
# freezes; no factor): common/definitions.INFRACTIONS.
PENALTY = {k.name: k.penalty for k in INFRACTIONS.values() if k.penalty is not None}
TERMINAL = tuple(k.name for k in INFRACTIONS.values() if k.terminal)

MIN_COLLISION_SPEED = STANDING_SPEED  # [m/s] the ego slower than this is not at fault
COLLISION_REPEAT = 5.0  # [s] one collision per other actor within this window
DEVIATION_DISTANCE = 30.0  # [m] from the route
BLOCKED_SPEED = STANDING_SPEED  # [m/s]
BLOCKED_TIME = 180.0  # [s]
TIMEOUT_PER_METRE = 0.8  # [s/m]
TIMEOUT_EXTRA = 5.0  # [s]
SIGNAL_REACH = 3.0  # [m] from the route: off the road the ego is not entering the junction past the light
LANE_MARGIN = 0.5  # [m] beyond half a lane width counts as outside the lanes
WRONG_WAY = math.radians(120.0)  # heading difference to the lane that counts as driving against it
GOAL_RADIUS = 10.0  # [m]
COMPLETION_RADIUS = 10.0  # [m] route points count as completed only when passed this close (as CARLA's)
LANE_CHANGE_COMMANDS = (COMMANDS["change_lane_left"], COMMANDS["change_lane_right"])
COMPLETE_FRACTION = 0.99
# [m] of the route's 1 m samples left unreached that still count as arrived: the expert stops its centre 1 m short
# of the end (expert.GOAL_MARGIN), which on a route under 100 m is less than 99 % of it, and a waypoint controller
# following its plan up to a metre shorter.
ARRIVAL_SLACK = 2.0


@dataclass
class Infraction:
    kind: str  # one of INFRACTION_KINDS
    time: float  # [s] simulation time since the route started
    x: float  # [m] ego position (world)
    y: float
    actor_id: str = ""
    actor_class: str = ""
    detail: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RouteScore:
    status: str  # "completed" | "running" | "failed: <reason>"
    route_completion: float  # [%]
    infraction_penalty: float  # IP in [0, 1]
    driving_score: float  # [%] RC × IP
    driven_m: float
    outside_lanes_m: float
    duration_s: float
    counts: dict[str, int] = field(default_factory=dict)


class InfractionMonitor:
    """Call `update` every tick; it returns the infractions that happened at that tick."""

    def __init__(self, route: Route, roadmap: RoadMap):
        self.route = route
        self.roadmap = roadmap
        self.tracker = RouteTracker(route)
        self.timeout = TIMEOUT_PER_METRE * route.length + TIMEOUT_EXTRA
        self.infractions: list[Infraction] = []
        self.status = "running"
        self.time = 0.0
        self.driven_m = 0.0
        self.outside_m = 0.0
        self._last_hit: dict[str, float] = {}
        self._slow_since: float | None = None
        self._prev: EgoState | None = None
        self._prev_front = -math.inf
        self._stop_min_speed: dict[int, float] = {}
        self.max_index = 0
        self._outside_now = False  # the outside-lanes event is logged once per excursion
        self._route_yaw = polyline_headings(route.dense)

    @property
    def done(self) -> bool:
        return self.status != "running"

    def update(self, time: float, ego: EgoState, actors: list[Actor],
               signal_states: dict[int, str]) -> list[Infraction]:
        if self.done:
            return []
        self.time = time
        new: list[Infraction] = []

        def add(kind: str, **kw) -> None:
            new.append(Infraction(kind, round(time, 3), round(ego.x, 3), round(ego.y, 3), **kw))

        i = self.tracker.update(ego.x, ego.y)
        if self.tracker.distance < COMPLETION_RADIUS:
            self.max_index = max(self.max_index, i)
        step = 0.0 if self._prev is None else math.hypot(ego.x - self._prev.x, ego.y - self._prev.y)
        self.driven_m += step

        self._collisions(ego, actors, add)

        # Signals, judged when the front bumper crosses the stop line.
        front = i * DENSE_SPACING + EGO_LENGTH / 2
        for k, sig in enumerate(self.route.signals):
            if sig.kind == "stop_sign" and sig.s_stop - STOP_ZONE <= front <= sig.s_stop + 0.5:
                self._stop_min_speed[k] = min(self._stop_min_speed.get(k, math.inf), ego.speed)
            if self._prev_front < sig.s_stop <= front and self.tracker.distance < SIGNAL_REACH:
                state = signal_states.get(k, "")
                if sig.kind == "traffic_light" and state in ("r", "R", "u"):
                    add("red_light", actor_id=sig.id, detail=f"entered the junction on red (link {sig.link_index})")
                elif sig.kind == "stop_sign" and self._stop_min_speed.get(k, math.inf) >= MIN_COLLISION_SPEED:
                    add("stop_sign", actor_id=sig.id, detail="left the stop zone without stopping")
        self._prev_front = front

        # Outside the route's lanes: off every lane, or against the lane's direction outside junctions.
        # Fast path: within 0.5 m of the route where it follows one lane's centre, heading along it.
        on_route_lane = (self.tracker.distance < 0.5 and self.route.command[i] not in LANE_CHANGE_COMMANDS
                         and abs(wrap_angle(ego.yaw - self._route_yaw[i])) < math.radians(60))
        if on_route_lane:
            off_lane = wrong_way = False
        else:
            lane, dist, lane_yaw = self.roadmap.nearest_lane(ego.x, ego.y, ego.yaw)
            off_lane = lane is None or dist > lane.width / 2 + LANE_MARGIN
            wrong_way = lane is not None and not lane.in_junction and abs(wrap_angle(ego.yaw - lane_yaw)) > WRONG_WAY
        outside = off_lane or wrong_way
        if outside:
            if not self._outside_now and step > 0:
                add("outside_route_lanes", detail="off the lanes" if off_lane else "against the lane direction")
            self.outside_m += step
        if step > 0:
            self._outside_now = outside

        # Ends of the route.
        if self.tracker.distance >= DEVIATION_DISTANCE:
            add("route_deviation", detail=f"{self.tracker.distance:.1f} m from the route")
            self.status = "failed: route_deviation"
        if ego.speed < BLOCKED_SPEED:
            self._slow_since = time if self._slow_since is None else self._slow_since
            if time - self._slow_since >= BLOCKED_TIME and not self.done:
                add("blocked", detail=f"below {BLOCKED_SPEED} m/s for {BLOCKED_TIME:.0f} s")
                self.status = "failed: blocked"
        else:
            self._slow_since = None
        near_goal = math.hypot(ego.x - self.route.goal[0], ego.y - self.route.goal[1]) <= GOAL_RADIUS
        unreached = len(self.route.dense) - 1 - self.max_index  # [m]
        arrived = self.completion > COMPLETE_FRACTION * 100 or unreached <= ARRIVAL_SLACK
        if not self.done and arrived and near_goal:
            self.status = "completed"
        if not self.done and time >= self.timeout:
            add("timeout", detail=f"{self.timeout:.0f} s allowed")
            self.status = "failed: timeout"

        self._prev = ego
        self.infractions.extend(new)
        return new

    def _collisions(self, ego: EgoState, actors: list[Actor], add) -> None:
        if ego.speed < MIN_COLLISION_SPEED or not actors:
            return
        ego_box = None
        reach = EGO_LENGTH / 2
        for a in actors:
            if math.hypot(a.x - ego.x, a.y - ego.y) > reach + max(a.length, a.width) / 2 + 0.5:
                continue
            if ego_box is None:
                ego_box = box_corners(ego.x, ego.y, ego.yaw, EGO_LENGTH, EGO_WIDTH)
            if not boxes_overlap(ego_box, box_corners(a.x, a.y, a.yaw, a.length, a.width)):
                continue
            last = self._last_hit.get(a.id)
            self._last_hit[a.id] = self.time
            if last is not None and self.time - last < COLLISION_REPEAT:
                continue
            kind = {"pedestrian": "collision_pedestrian", "static": "collision_static"}.get(a.cls, "collision_vehicle")
            add(kind, actor_id=a.id, actor_class=a.cls, detail=f"at {ego.speed:.1f} m/s")

    @property
    def completion(self) -> float:
        """RC [%]: share of the route's 1 m samples reached; 100 once the route is completed."""
        if self.status == "completed":
            return 100.0
        n = max(1, len(self.route.dense) - 1)
        return 100.0 * min(1.0, self.max_index / n)

    def score(self) -> RouteScore:
        ip = 1.0
        counts = {k: 0 for k in INFRACTION_KINDS}
        for inf in self.infractions:
            counts[inf.kind] += 1
            ip *= PENALTY.get(inf.kind, 1.0)
        outside_pct = min(100.0, 100.0 * self.outside_m / max(self.route.length, 1e-6))
        ip *= 1.0 - outside_pct / 100.0
        rc = self.completion
        return RouteScore(
            status=self.status, route_completion=round(rc, 3), infraction_penalty=round(ip, 5),
            driving_score=round(rc * ip, 3), driven_m=round(self.driven_m, 2), outside_lanes_m=round(self.outside_m, 2),
            duration_s=round(self.time, 3), counts=counts,
        )
