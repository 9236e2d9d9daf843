"""What the log records the ego perceives at a frame: the objects around it with their relation to its lane, and
the affordances — the light and stop sign ahead, the lead vehicle, the expert's hazard flags, the lane
(docs/design.md section 3). The expert sees the same world through its own rules; this is what a frame says."""

from __future__ import annotations

import math

import numpy as np

from promptdrive.common.definitions import light_colour

from .expert import ExpertDecision
from .geometry import world_to_ego, wrap_angle
from .logformat import Affordances, Lane, LeadVehicle, ObjectFrame, StopSign, TrafficLight, rounded
from .roadmap import RoadMap
from .routes import DENSE_SPACING, Route
from .vehicle_model import EGO_LENGTH
from .world import VEHICLE_CLASSES, Actor, EgoState

OBJECT_RADIUS = 50.0  # [m] objects recorded around the ego; also how far ahead lights and stop signs are
SIGNAL_BEHIND = 0.5  # [m] a stop line the front bumper has just passed still counts as ahead


def object_record(a: Actor, ego: EgoState, route: Route, headings: np.ndarray, roadmap: RoadMap,
                  i: int) -> ObjectFrame:
    """One object of /perception/objects: its box and velocity in the ego frame, its lane relation. `i`: the
    ego's progress index on the dense route; `headings`: the route's headings per dense point."""
    (x, y), = world_to_ego((a.x, a.y), ego.x, ego.y, ego.yaw)
    yaw = wrap_angle(a.yaw - ego.yaw)
    relation, along = lane_relation(a, route, headings, roadmap, i)
    return ObjectFrame(
        id=a.id, cls=a.cls, x=rounded(x), y=rounded(y), z=rounded(a.height / 2), length=rounded(a.length, 2),
        width=rounded(a.width, 2), height=rounded(a.height, 2), yaw=rounded(yaw, 4),
        vx=rounded(a.speed * math.cos(yaw)), vy=rounded(a.speed * math.sin(yaw)), lane_relation=relation,
        distance=rounded(math.hypot(x, y), 2), along_route=None if along is None else rounded(along, 1),
    )


def lane_relation(a: Actor, route: Route, headings: np.ndarray, roadmap: RoadMap, i: int) -> tuple[str, float | None]:
    """Where an actor is relative to the ego's lane of the route — same_lane, left, right, opposite, crossing,
    sidewalk (a pedestrian off the road) or other (props and anyone off the route's road) — and, for vehicles
    beside the route, how far along the route from the ego's progress point they are [m]."""
    if a.cls == "static":
        return "other", None
    if a.cls == "pedestrian":
        lane, dist, _ = roadmap.nearest_lane(a.x, a.y)
        return ("crossing" if lane is not None and dist <= lane.width / 2 else "sidewalk"), None
    lo = max(0, i - 60)
    j = lo + int(np.argmin(((route.dense[lo : i + 80] - (a.x, a.y)) ** 2).sum(axis=1)))
    p, heading = route.dense[j], headings[j]
    lateral = -math.sin(heading) * (a.x - p[0]) + math.cos(heading) * (a.y - p[1])
    half = route.width[j] / 2
    if abs(lateral) > 7 * half:
        return "other", None
    along = (j - i) * DENSE_SPACING
    dyaw = abs(wrap_angle(a.yaw - heading))
    if dyaw > math.radians(135):
        return "opposite", along
    if dyaw > math.radians(45):
        return "crossing", along
    if abs(lateral) <= half:
        return "same_lane", along
    return ("left" if lateral > 0 else "right"), along


def affordances(ego: EgoState, decision: ExpertDecision, route: Route, roadmap: RoadMap, i: int,
                objects: list[ObjectFrame], states: dict[int, str], cleared_stops: set[int]) -> Affordances:
    """The affordances of /perception/affordances. `objects`: the frame's object records; `states`: the route's
    signal states by signal index; `cleared_stops`: stop signs the expert has stopped at already (they no longer
    bind)."""
    light, stop = signals_ahead(route, i, states, cleared_stops)
    lane, offset = roadmap.lane_offset(ego.x, ego.y, ego.yaw)
    return Affordances(
        traffic_light=light, stop_sign=stop, in_junction=bool(route.in_junction[i]),
        lead_vehicle=lead_vehicle(objects, ego.speed),
        hazard_vehicle=decision.hazard_vehicle, hazard_pedestrian=decision.hazard_pedestrian,
        hazard_red_light=decision.hazard_red_light, hazard_stop_sign=decision.hazard_stop_sign,
        should_slow=decision.should_slow, should_brake=decision.should_brake,
        lane=Lane(index=lane.index if lane else 0, count=lane.count if lane else 0,
                  width=rounded(lane.width if lane else route.width[i], 2), offset=rounded(offset)),
    )


def signals_ahead(route: Route, i: int, states: dict[int, str],
                  cleared_stops: set[int]) -> tuple[TrafficLight | None, StopSign | None]:
    """The first traffic light and the first stop sign within OBJECT_RADIUS of the front bumper, with the distance
    to their stop line along the route (None where there is none)."""
    front = i * DENSE_SPACING + EGO_LENGTH / 2
    light = stop = None
    for k, sig in enumerate(route.signals):
        dist = sig.s_stop - front
        if dist < -SIGNAL_BEHIND or dist > OBJECT_RADIUS:
            continue
        if sig.kind == "traffic_light" and light is None:
            state = light_colour(states.get(k, "G")) or "green"
            light = TrafficLight(id=sig.id, state=state, distance=rounded(max(dist, 0.0), 2))
        elif sig.kind == "stop_sign" and stop is None and k not in cleared_stops:
            stop = StopSign(id=sig.id, distance=rounded(max(dist, 0.0), 2))
    return light, stop


def lead_vehicle(objects: list[ObjectFrame], ego_speed: float) -> LeadVehicle | None:
    """The nearest vehicle ahead in the ego's lane, the gap bumper to bumper along the route, and the time to
    collision when the ego closes in on it."""
    ahead = [o for o in objects if o.cls in VEHICLE_CLASSES and o.lane_relation == "same_lane"
             and o.along_route is not None and o.along_route > 0]
    if not ahead:
        return None
    o = min(ahead, key=lambda o: o.along_route)
    gap = o.along_route - EGO_LENGTH / 2 - o.length / 2
    rel = o.vx - ego_speed
    return LeadVehicle(id=o.id, gap=rounded(gap, 2), relative_speed=rounded(rel),
                       ttc=rounded(gap / -rel, 2) if rel < -1e-3 and gap > 0 else None)
