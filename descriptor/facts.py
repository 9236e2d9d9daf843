"""Facts: the typed record a template renders, computed from one logged frame and nothing else.

Every statement a template can make comes from a field here, and every field is read off the log's ground truth
(so tests can check the description against the log). Units: metres, m/s, seconds; positions in the ego frame
(x forward, y left).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from promptdrive.collector.logformat import Frame

RELATIONS = ("same_lane", "left", "right", "opposite", "crossing")  # a lane relation of the log
PEDESTRIAN_RANGE = 30.0  # [m] pedestrians nearer than this are always mentioned
COLLISION_TTC = 4.0  # [s] an object closing in faster than this is "on a collision course"
MAX_OBJECTS = 6  # mentioned per frame, nearest first


@dataclass
class ObjectFact:
    id: str
    cls: str  # car, truck, bus, bicycle, motorcycle, pedestrian
    relation: str  # same_lane, left, right, opposite, crossing, sidewalk
    x: float  # [m] ego frame
    y: float  # [m]
    distance: float  # [m]
    speed: float  # [m/s] its own
    closing_ttc: float | None  # [s] time until it reaches the ego at the current closing speed, if closing
    why: str  # nearest_in_lane | pedestrian | collision_course


@dataclass
class Facts:
    """Self status, command, the objects that matter, signals, junction, lanes, lead vehicle, action and reason."""

    sample_id: str  # run/route/frame, stable across rebuilds
    # Self status.
    speed: float  # [m/s]
    accel: float  # [m/s^2]
    speed_limit: float  # [m/s]
    latitude: float  # [deg]
    longitude: float  # [deg]
    # Task command.
    command: str  # follow_lane, left, right, straight, change_lane_left, change_lane_right
    target_x: float  # [m] ego frame, the next far target point
    target_y: float
    target_distance: float  # [m]
    # Perception.
    objects: list[ObjectFact]
    traffic_light: str | None  # red, yellow, green (the light the ego approaches), None without one within 50 m
    traffic_light_distance: float | None  # [m] front bumper to its stop line
    stop_sign_distance: float | None  # [m]
    in_junction: bool
    lane_index: int  # 0 = rightmost
    lane_count: int
    lead_id: str | None
    lead_gap: float | None  # [m] bumper to bumper
    lead_relative_speed: float | None  # [m/s] lead minus ego
    lead_ttc: float | None  # [s]
    hazards: list[str] = field(default_factory=list)  # vehicle, pedestrian, red_light, stop_sign
    # Driving action (the expert's) and its reason.
    waypoints: list[tuple[float, float]] = field(default_factory=list)  # 4 at 0.5 s, ego frame
    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0
    target_speed: float = 0.0  # [m/s]
    reason: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def facts_of(frame: Frame) -> Facts:
    ego, plan, aff = frame.ego, frame.plan, frame.affordances
    objects = _objects_that_matter(frame)
    light = aff.traffic_light
    lead = aff.lead_vehicle
    hazards = [name for name, on in (("vehicle", aff.hazard_vehicle), ("pedestrian", aff.hazard_pedestrian),
                                     ("red_light", aff.hazard_red_light), ("stop_sign", aff.hazard_stop_sign)) if on]
    tx, ty = plan.far_target
    return Facts(
        sample_id=f"{frame.run}/{frame.route:05d}/{frame.index:05d}",
        speed=ego.speed, accel=ego.accel, speed_limit=ego.speed_limit, latitude=ego.latitude,
        longitude=ego.longitude, command=plan.command_name, target_x=tx, target_y=ty,
        target_distance=round(math.hypot(tx, ty), 3), objects=objects,
        traffic_light=light["state"] if light else None, traffic_light_distance=light["distance"] if light else None,
        stop_sign_distance=aff.stop_sign["distance"] if aff.stop_sign else None, in_junction=aff.in_junction,
        lane_index=aff.lane["index"], lane_count=aff.lane["count"],
        lead_id=lead["id"] if lead else None, lead_gap=lead["gap"] if lead else None,
        lead_relative_speed=lead["relative_speed"] if lead else None, lead_ttc=lead["ttc"] if lead else None,
        hazards=hazards, waypoints=[(p[0], p[1]) for p in frame.waypoints], steer=ego.steer,
        throttle=ego.throttle, brake=ego.brake, target_speed=ego.target_speed, reason=frame.reason,
    )


def _objects_that_matter(frame: Frame) -> list[ObjectFact]:
    """The nearest object per lane relation (ahead for the ego's lane), pedestrians near, anything closing fast."""
    chosen: dict[str, tuple[object, str]] = {}
    movers = [o for o in frame.objects if o.cls != "static"]
    for rel in RELATIONS:
        cands = [o for o in movers if o.lane_relation == rel and (rel != "same_lane" or o.x > 0)]
        if cands:
            o = min(cands, key=lambda o: o.distance)
            chosen.setdefault(o.id, (o, "nearest_in_lane"))
    ego_v = frame.ego.speed
    for o in movers:
        if o.cls == "pedestrian" and o.distance <= PEDESTRIAN_RANGE:
            chosen.setdefault(o.id, (o, "pedestrian"))
        ttc = closing_ttc(o.x, o.y, o.vx, o.vy, ego_v)
        if ttc is not None and ttc < COLLISION_TTC and o.x > 0:
            chosen.setdefault(o.id, (o, "collision_course"))
    return [ObjectFact(o.id, o.cls, o.lane_relation, o.x, o.y, o.distance, round(math.hypot(o.vx, o.vy), 3),
                       closing_ttc(o.x, o.y, o.vx, o.vy, ego_v), why)
            for o, why in sorted(chosen.values(), key=lambda t: t[0].distance)[:MAX_OBJECTS]]


def closing_ttc(x: float, y: float, vx: float, vy: float, ego_speed: float) -> float | None:
    """[s] until an object at (x, y) with velocity (vx, vy) (ego axes, not relative) reaches the ego at the rate
    their distance shrinks; None when it does not shrink."""
    distance = math.hypot(x, y)
    if distance < 1e-6:
        return 0.0
    closing = -((vx - ego_speed) * x + vy * y) / distance
    return round(distance / closing, 2) if closing > 0.1 else None
