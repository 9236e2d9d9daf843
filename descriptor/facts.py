"""Facts: the typed record a template renders, computed from one logged frame and nothing else.

Every statement a template can make comes from a field here, and every field is read off the log's ground truth
(so tests can check the description against the log). Units: metres, m/s, seconds, degrees; positions in the ego
frame (x forward, y left, origin at the ego's centre). Every number is a float32, as the corpus columns store it,
so a number the text writes is the column's value at the codec's precision.

One definition per quantity (docs/corpus.md):
- an object's `distance`: centre to centre, straight line; it is the only distance the text gives for an object
  (in perception and in the reason alike);
- a traffic light's or a stop sign's distance: the ego's front bumper to the stop line;
- the goal's distance: the ego's front bumper to the route's end;
- `lead_gap` (bumper to bumper, along the route) is a column only, never written in the text.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from promptdrive.collector.logformat import Frame
from promptdrive.common.definitions import STOPPED_SPEED, disagreement, sample_id

from .codec import NumberCodec

RELATIONS = ("same_lane", "left", "right", "opposite", "crossing")  # a lane relation of the log
PEDESTRIAN_RANGE = 30.0  # [m] pedestrians nearer than this are always mentioned
COLLISION_TTC = 4.0  # [s] an object closing in faster than this is "on a collision course"
MAX_OBJECTS = 6  # mentioned per frame besides the lead and the expert's yield target, nearest first
HOLD_TARGET = 0.05  # [m/s] a target speed below this means the expert holds the car still
ACCELERATING_MARGIN = 0.5  # [m/s] below its target speed by more than this, the expert is accelerating
# Bearings: the direction of an object's centre seen from the ego's, 45° sectors from straight ahead.
BEARINGS = ("ahead", "front-left", "left", "rear-left", "behind", "rear-right", "right", "front-right")
AHEAD_BEARINGS = frozenset({"ahead", "front-left", "front-right"})
# An object's direction of travel relative to the ego's heading.
MOTIONS = ("stopped", "same_direction", "opposite_direction", "leftward", "rightward")
# What the expert does, from its controls (the label): see action_of.
ACTIONS = ("hold", "brake", "coast", "accelerate", "keep")
TEXT_CONTROL_DECIMALS = NumberCodec.control_decimals  # the precision the shipped codec writes controls with


@dataclass
class ObjectFact:
    id: str
    cls: str  # car, truck, bus, bicycle, motorcycle, pedestrian
    relation: str  # same_lane, left, right, opposite, crossing, sidewalk, other (the log's lane relation)
    x: float  # [m] ego frame
    y: float  # [m]
    distance: float  # [m] centre to centre
    speed: float  # [m/s] its own
    closing_ttc: float | None  # [s] time until it reaches the ego at the current closing speed, if closing
    why: str  # lead | blocker | nearest_in_lane | pedestrian | collision_course
    bearing: str = "ahead"  # one of BEARINGS
    motion: str = "stopped"  # one of MOTIONS
    heading: float = 0.0  # [deg] its heading relative to the ego's, (-180, 180], positive to the left


@dataclass
class Facts:
    """Self status, command, the objects that matter, signals, junction, lanes, lead vehicle, action and reason."""

    sample_id: str  # run/route/frame, stable across rebuilds
    # Self status: what the car knows before it acts.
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
    stop_sign_distance: float | None  # [m] front bumper to its stop line
    in_junction: bool
    lane_index: int  # 0 = rightmost
    lane_count: int
    lead_id: str | None
    lead_gap: float | None  # [m] bumper to bumper, along the route (a column only)
    lead_relative_speed: float | None  # [m/s] lead minus ego
    lead_ttc: float | None  # [s]
    hazards: list[str] = field(default_factory=list)  # vehicle, pedestrian, red_light, stop_sign
    weather: str = "clear_noon"  # the weather and lighting preset (collector.sensors.weather.PRESETS)
    # The control applied at the previous tick (self status; never the label).
    prev_steer: float = 0.0
    prev_throttle: float = 0.0
    prev_brake: float = 0.0
    # Driving action (the expert's, the label) and why.
    waypoints: list[tuple[float, float]] = field(default_factory=list)  # 4 at 0.5 s, ego frame
    waypoints_valid: int = 4  # how many lie before the route's end (the rest repeat its last pose)
    steer: float = 0.0
    throttle: float = 0.0
    brake: float = 0.0
    target_speed: float = 0.0  # [m/s]
    action: str = "keep"  # one of ACTIONS, from the controls
    cause: str = "lane"  # what bounds the expert's speed (definitions.CAUSES)
    cause_id: str | None = None  # the object the cause is about (follow, yield), if it is described
    goal_distance: float | None = None  # [m] front bumper to the route's end, when the goal is the cause
    reason: str = ""  # action:cause, e.g. "brake:red_light" (the text is the template's)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Proposal:
    """What a driving model proposed at a frame (tasks 2 and 3): its waypoints and own controls, the controls
    the waypoint controller makes of its waypoints, its uncertainty, and how far the two controls are apart. float32, as
    the corpus's `proposal` column stores them."""

    waypoints: list[tuple[float, float]]  # 4 at 0.5 s, ego frame [m]
    steer: float
    throttle: float
    brake: float
    pid_steer: float
    pid_throttle: float
    pid_brake: float
    uncertainty: float | None = None
    disagreement: float = 0.0  # common/definitions.disagreement of own and PID

    @classmethod
    def of(cls, waypoints, steer, throttle, brake, pid_steer, pid_throttle, pid_brake, uncertainty=None):
        own, pid = (f32(steer), f32(throttle), f32(brake)), (f32(pid_steer), f32(pid_throttle), f32(pid_brake))
        return cls([(f32(x), f32(y)) for x, y in waypoints], *own, *pid, _opt32(uncertainty),
                   f32(disagreement(own, pid)))


def f32(value: float) -> float:
    """The value as the corpus stores it (float32), so that text and column agree."""
    return float(np.float32(value))


def _opt32(value: float | None) -> float | None:
    return None if value is None else f32(value)


def action_of(steer: float, throttle: float, brake: float, speed: float, target_speed: float) -> str:
    """What the controls do: hold (braking at rest towards a stop), brake, coast (neither pedal), accelerate
    (throttle, below the target speed by more than ACCELERATING_MARGIN) or keep (throttle near the target)."""
    if brake > 0:
        return "hold" if speed < STOPPED_SPEED and target_speed < HOLD_TARGET else "brake"
    if throttle <= 0:
        return "coast"
    return "accelerate" if speed < target_speed - ACCELERATING_MARGIN else "keep"


def facts_of(frame: Frame) -> Facts:
    ego, plan, aff = frame.ego, frame.plan, frame.affordances
    lead = aff.lead_vehicle
    objects = _objects_that_matter(frame, lead["id"] if lead else None)
    light = aff.traffic_light
    hazards = [name for name, on in (("vehicle", aff.hazard_vehicle), ("pedestrian", aff.hazard_pedestrian),
                                     ("red_light", aff.hazard_red_light), ("stop_sign", aff.hazard_stop_sign)) if on]
    tx, ty = f32(plan.far_target[0]), f32(plan.far_target[1])
    speed, target_speed = f32(ego.speed), f32(ego.target_speed)
    steer, throttle, brake = f32(ego.steer), f32(ego.throttle), f32(ego.brake)
    # The action of the controls as the text writes them: a brake of 0.004 reads "brake 0.00", which is no braking.
    action = action_of(*(round(v, TEXT_CONTROL_DECIMALS) for v in (steer, throttle, brake)), speed, target_speed)
    described = {o.id for o in objects}
    cause_id = frame.blocker_id if frame.blocker_id in described else None
    return Facts(
        sample_id=sample_id(frame.run, frame.route, frame.index),
        speed=speed, accel=f32(ego.accel), speed_limit=f32(ego.speed_limit), latitude=ego.latitude,
        longitude=ego.longitude, command=plan.command_name, target_x=tx, target_y=ty,
        target_distance=f32(math.hypot(tx, ty)), objects=objects,
        traffic_light=light["state"] if light else None,
        traffic_light_distance=f32(light["distance"]) if light else None,
        stop_sign_distance=f32(aff.stop_sign["distance"]) if aff.stop_sign else None, in_junction=aff.in_junction,
        lane_index=aff.lane["index"], lane_count=aff.lane["count"],
        lead_id=lead["id"] if lead else None, lead_gap=_opt32(lead["gap"]) if lead else None,
        lead_relative_speed=_opt32(lead["relative_speed"]) if lead else None,
        lead_ttc=_opt32(lead["ttc"]) if lead else None,
        hazards=hazards, weather=frame.weather,
        prev_steer=f32(ego.prev_steer), prev_throttle=f32(ego.prev_throttle), prev_brake=f32(ego.prev_brake),
        waypoints=[(f32(p[0]), f32(p[1])) for p in frame.waypoints], waypoints_valid=frame.waypoints_valid,
        steer=steer, throttle=throttle, brake=brake, target_speed=target_speed, action=action, cause=frame.cause,
        cause_id=cause_id,
        goal_distance=_opt32(frame.cause_distance) if frame.cause == "goal" else None,
        reason=f"{action}:{frame.cause}",
    )


def is_cruising(f: Facts) -> bool:
    """A repetitive frame: keeping the lane's speed on a plain road, nothing closing in, no light, sign or junction
    (what pd-describe --cruise-keep down-samples)."""
    return (f.action == "keep" and f.cause == "lane" and f.command == "follow_lane" and not f.in_junction
            and f.traffic_light is None and f.stop_sign_distance is None
            and not any(o.closing_ttc is not None and o.closing_ttc < COLLISION_TTC for o in f.objects))


def bearing_of(x: float, y: float) -> str:
    """The 45° sector (BEARINGS) of the direction (x, y) in the ego frame."""
    angle = math.degrees(math.atan2(y, x)) % 360.0
    return BEARINGS[int(((angle + 22.5) % 360.0) // 45.0)]


def motion_of(speed: float, heading_deg: float) -> str:
    """MOTIONS: stopped, or the ego-relative direction of travel (heading positive to the left)."""
    if speed < STOPPED_SPEED:
        return "stopped"
    if abs(heading_deg) <= 45.0:
        return "same_direction"
    if abs(heading_deg) >= 135.0:
        return "opposite_direction"
    return "leftward" if heading_deg > 0 else "rightward"


def _objects_that_matter(frame: Frame, lead_id: str | None) -> list[ObjectFact]:
    """The lead and the expert's yield or follow target always; then the nearest object per lane relation (ahead
    for the ego's lane), pedestrians near, anything closing fast; MAX_OBJECTS of those, nearest first."""
    movers = [o for o in frame.objects if o.cls != "static"]
    by_id = {o.id: o for o in movers}
    forced: dict[str, tuple[object, str]] = {}
    for oid, why in ((frame.blocker_id, "blocker"), (lead_id, "lead")):
        if oid and oid in by_id and oid not in forced:
            forced[oid] = (by_id[oid], why)
    chosen: dict[str, tuple[object, str]] = {}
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
    others = sorted((v for k, v in chosen.items() if k not in forced), key=lambda t: t[0].distance)
    picked = sorted([*forced.values(), *others[:MAX_OBJECTS]], key=lambda t: t[0].distance)
    out = []
    for o, why in picked:
        speed = f32(math.hypot(o.vx, o.vy))
        heading = f32(math.degrees(math.atan2(o.vy, o.vx))) if speed >= STOPPED_SPEED else f32(
            math.degrees(o.yaw))
        out.append(ObjectFact(o.id, o.cls, o.lane_relation, f32(o.x), f32(o.y), f32(o.distance), speed,
                              _opt32(closing_ttc(o.x, o.y, o.vx, o.vy, ego_v)), why, bearing_of(o.x, o.y),
                              motion_of(speed, heading), heading))
    return out


def closing_ttc(x: float, y: float, vx: float, vy: float, ego_speed: float) -> float | None:
    """[s] until an object at (x, y) with velocity (vx, vy) (ego axes, not relative) reaches the ego at the rate
    their distance shrinks; None when it does not shrink."""
    distance = math.hypot(x, y)
    if distance < 1e-6:
        return 0.0
    closing = -((vx - ego_speed) * x + vy * y) / distance
    return round(distance / closing, 2) if closing > 0.1 else None
