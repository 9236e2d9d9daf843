"""The route log format: topics, the records their messages hold, and the typed frame a log holds (docs/design.md
section 3, docs/log-format.md).

One MCAP file per route. Messages are JSON; Foxglove's well-known schemas (poses, transforms, GPS fixes, scene
entities) are used where one exists, so a log opens in Foxglove; the rest are `promptdrive.*` records.
Timestamps are simulation time since the route's start, so the same route always gives the same bytes.
A field is only ever appended to a record; removing or changing one bumps LOG_FORMAT_VERSION.

Each `promptdrive.*` record is defined once, as a dataclass (its fields' types and units): its JSON schema (what
the writer registers), the message the runner writes (`to_message`) and the record the reader makes
(`from_message`) are derived from it, so the three cannot disagree.
"""

from __future__ import annotations

import json
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from functools import cache
from types import NoneType, UnionType
from typing import (
    TYPE_CHECKING, Annotated, Any, Callable, TypedDict, Union, get_args, get_origin, get_type_hints, is_typeddict,
)

from .infractions import Infraction, RouteScore

if TYPE_CHECKING:
    import numpy as np

LOG_FORMAT_VERSION = 2  # 2: the previous tick's control in /ego/state, the expert's cause in /expert/decision
PROFILE = "promptdrive"
METADATA_ROUTE = "promptdrive.route"  # simulator, town, seed, config and its hash, versions
METADATA_PLAN = "promptdrive.plan"  # the route itself (Route.to_json)
METADATA_SENSORS = "promptdrive.sensors"  # calibration of every sensor and the weather preset, as JSON
# The route metadata's `labels` (JSON) of DAgger logs, whose labels are the expert's where an agent drove:
# {"kind": DAGGER_LABELS, "beta", "waypoints": "expert_rollout"}; absent in logs whose labels are the driven ones.
DAGGER_LABELS = "dagger"
# Recovery data (pd-collect --perturb): {"kind": RECOVERY_LABELS, "waypoints": "expert_rollout"}; the control and
# the waypoints are the expert's from the state reached, not the perturbed control that was applied.
RECOVERY_LABELS = "recovery"
WORLD_FRAME = "map"
EGO_FRAME = "ego"


# Topics: name -> schema name.
TOPIC_POSE = "/ego/pose"
TOPIC_TF = "/tf"
TOPIC_GPS = "/ego/gps"
TOPIC_EGO = "/ego/state"
TOPIC_ROUTE = "/route/plan"
TOPIC_OBJECTS = "/perception/objects"
TOPIC_SCENE = "/perception/scene"
TOPIC_AFFORDANCES = "/perception/affordances"
TOPIC_EXPERT = "/expert/decision"
TOPIC_WAYPOINTS = "/labels/waypoints"
TOPIC_INFRACTION = "/events/infraction"
TOPIC_SUMMARY = "/route/summary"
TOPIC_ROUTE_MAP = "/map/route"
TOPIC_CAMERA = "/camera/front"
TOPIC_CAMERA_CALIBRATION = "/camera/calibration"
TOPIC_LIDAR = "/lidar/range_image"
TOPIC_POINTS = "/lidar/points"  # only with --viewable
TOPIC_AGENT = "/agent/output"  # only in evaluations: what the agent that drives answered

SCHEMA_OF_TOPIC = {
    TOPIC_POSE: "foxglove.PoseInFrame",
    TOPIC_TF: "foxglove.FrameTransform",
    TOPIC_GPS: "foxglove.LocationFix",
    TOPIC_EGO: "promptdrive.EgoState",
    TOPIC_ROUTE: "promptdrive.RoutePlan",
    TOPIC_OBJECTS: "promptdrive.Objects",
    TOPIC_SCENE: "foxglove.SceneUpdate",
    TOPIC_AFFORDANCES: "promptdrive.Affordances",
    TOPIC_EXPERT: "promptdrive.ExpertDecision",
    TOPIC_WAYPOINTS: "promptdrive.Waypoints",
    TOPIC_INFRACTION: "promptdrive.Infraction",
    TOPIC_SUMMARY: "promptdrive.RouteSummary",
    TOPIC_ROUTE_MAP: "foxglove.SceneUpdate",
    # Protobuf (Foxglove's own schemas): binary payloads stay compact.
    TOPIC_CAMERA: "foxglove.CompressedImage",
    TOPIC_CAMERA_CALIBRATION: "foxglove.CameraCalibration",
    TOPIC_LIDAR: "foxglove.RawImage",  # mono16 range image: beams × azimuths, centimetres
    TOPIC_POINTS: "foxglove.PointCloud",
    TOPIC_AGENT: "promptdrive.AgentOutput",
}
PROTOBUF_TOPICS = frozenset({TOPIC_CAMERA, TOPIC_CAMERA_CALIBRATION, TOPIC_LIDAR, TOPIC_POINTS})


# --- the records of the promptdrive.* topics ---------------------------------------------------------------------
def _obj(props: dict, required: bool = True) -> dict:
    out = {"type": "object", "properties": props}
    if required:
        out["required"] = list(props)
    return out


_NUM = {"type": "number"}
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_XY = {"type": "array", "items": _NUM, "minItems": 2, "maxItems": 2}



class SchemaOf:
    """Annotated metadata: the JSON schema of a type where its Python type says less (hashable, as typing needs)."""

    def __init__(self, schema: dict):
        self.schema = schema


XY = Annotated[list[float], SchemaOf(_XY)]  # a point (x, y): a list of two numbers


@dataclass
class EgoFrame:
    x: float  # [m] world
    y: float
    yaw: float  # [rad] world
    latitude: float  # [deg] GPS-like, from the town's local tangent plane
    longitude: float
    speed: float  # [m/s]
    accel: float  # [m/s^2]
    yaw_rate: float  # [rad/s]
    steer: float  # the controls at this tick: the expert's where it drives or labels (pd-collect, DAgger), else the
    # applied ones (a pd-eval log of an agent)
    throttle: float
    brake: float
    target_speed: float  # [m/s]
    speed_limit: float  # [m/s]
    # The control applied at the previous tick: what the car knows before it acts (zeros at the first tick).
    prev_steer: float
    prev_throttle: float
    prev_brake: float


@dataclass
class RouteFrame:
    command: int  # RoadOption id (routes.COMMANDS)
    command_name: str
    far_target: XY  # [m] ego frame
    far_target_world: XY  # [m]
    far_command: int
    next_points: list[XY]  # [m] ego frame, the next dense route points
    progress_m: float
    remaining_m: float


@dataclass
class ObjectFrame:
    id: str
    cls: str
    x: float  # [m] ego frame, box centre
    y: float
    z: float
    length: float
    width: float
    height: float
    yaw: float  # [rad] ego frame
    vx: float  # [m/s] ego frame
    vy: float
    lane_relation: str  # same_lane | left | right | opposite | crossing | sidewalk | other
    distance: float  # [m] centre to centre
    along_route: float | None  # [m] along the route from the ego's progress point (vehicles near the route)


@dataclass
class ObjectsFrame:
    objects: list[ObjectFrame]  # every object within 50 m


# The affordances' parts stay dicts in the reader's records (TypedDicts: typed, and plain dicts at run time).
class TrafficLight(TypedDict):
    id: str
    state: str  # red | yellow | green
    distance: float  # [m] front bumper to the stop line


class StopSign(TypedDict):
    id: str
    distance: float  # [m] front bumper to the stop line


class LeadVehicle(TypedDict):
    id: str
    gap: float  # [m] bumper to bumper, along the route
    relative_speed: float  # [m/s] lead − ego
    ttc: float | None  # [s] time to collision, None unless the ego closes in


class Lane(TypedDict):
    index: int  # 0 = rightmost
    count: int
    width: float  # [m]
    offset: float  # [m] left of the lane centre


@dataclass
class Affordances:
    traffic_light: TrafficLight | None
    stop_sign: StopSign | None
    in_junction: bool
    lead_vehicle: LeadVehicle | None
    hazard_vehicle: bool
    hazard_pedestrian: bool
    hazard_red_light: bool
    hazard_stop_sign: bool
    should_slow: bool
    should_brake: bool
    lane: Lane


@dataclass
class ExpertFrame:
    reason: str  # the expert's own note on its binding constraint ("braking: red light in 18 m")
    target_speed: float  # [m/s]
    blocker_id: str  # the actor it follows or yields to ("" if none)
    aim: XY  # [m] ego frame, its aim point
    cause: str  # what bounds the target speed (definitions.CAUSES)
    emergency: bool  # braking past the comfortable bound
    # Steer, throttle, brake: its own, whoever drives. Appended within version 2 (the shipped sample log predates
    # it), so a log without it reads as [].
    control: list[float] = field(default_factory=list, kw_only=True)
    cause_distance: float | None  # [m] front bumper to where the cause applies (None for the lane)


@dataclass
class WaypointsFrame:
    dt: float  # [s] between the waypoints
    points: list[XY]  # [m] the future ego positions in this frame's ego frame
    valid: int  # how many lie before the route's end (the rest repeat the final pose)


@dataclass
class AgentFrame:
    """What the agent that drives an evaluation answered (the control it holds until its next answer)."""

    steer: float
    throttle: float
    brake: float
    waypoints: list[XY]  # [m] ego frame; [] if it predicts none
    text: str  # an LM's answer, "" if none
    uncertainty: float | None
    requeries: int
    parse_failed: bool
    latency_ms: float  # [ms] of its last call
    uncertainty_triggered: bool = False  # driver+lm: the LM was asked to correct the driver at this answer
    own_control: list[float] = field(default_factory=list)  # a driver's control head (steer, throttle, brake); []
    # driver+lm, where the LM was asked: what the driver proposed (its waypoints' control through the PID, and the
    # waypoints), which the LM's answer replaced; [] elsewhere
    proposal: list[float] = field(default_factory=list)
    proposal_waypoints: list[XY] = field(default_factory=list)
    # driver+guard, where its safety layer slowed the driver's plan (whose waypoints are then the proposal's): why
    # ("lidar": a return in the corridor; "light", "stop_sign": a line its head sees), the gap [m] to it and the
    # speed [m/s] it allowed; "" and None elsewhere
    guard_reason: str = ""
    guard_gap_m: float | None = None
    guard_speed: float | None = None
    # a driver with a target-speed head: the speed [m/s] the head expects and its 0 m/s class's share; None
    # elsewhere (where the plan crawls, these say whether the head or the waypoints slowed it)
    head_speed: float | None = None
    head_hold: float | None = None


@dataclass(kw_only=True)
class RouteSummary(RouteScore):
    frames: int  # recorded
    ticks: int  # simulated


# --- JSON schemas, messages and records derived from the dataclasses ------------------------------------------------
_PRIMITIVES = {float: _NUM, int: _INT, str: _STR, bool: _BOOL}


def _nullable(schema: dict) -> dict:
    return {"anyOf": [schema, {"type": "null"}]}


def _field_types(cls: type) -> dict[str, Any]:
    """A dataclass's or TypedDict's field types by name, in field order."""
    hints = get_type_hints(cls, include_extras=True)
    names = [f.name for f in fields(cls)] if is_dataclass(cls) else list(hints)
    return {name: hints[name] for name in names}


def _optional_of(t) -> Any:
    """T of `T | None`, else None."""
    if get_origin(t) in (Union, UnionType):
        args = get_args(t)
        if len(args) == 2 and NoneType in args:
            return args[0] if args[1] is NoneType else args[1]
    return None


def _is_record(t) -> bool:
    return isinstance(t, type) and (is_dataclass(t) or is_typeddict(t))


def json_schema(t) -> dict:
    """The JSON schema of a field type: float, int, str, bool, list[T], dict (any object), T | None, a dataclass
    or TypedDict (an object whose every field is required) and Annotated[T, schema]."""
    if get_origin(t) is Annotated:
        return next(m.schema for m in t.__metadata__ if isinstance(m, SchemaOf))
    if t in _PRIMITIVES:
        return _PRIMITIVES[t]
    if (inner := _optional_of(t)) is not None:
        return _nullable(json_schema(inner))
    if get_origin(t) is list:
        return {"type": "array", "items": json_schema(get_args(t)[0])}
    if t is dict or get_origin(t) is dict:
        return {"type": "object"}
    if _is_record(t):
        return _obj({name: json_schema(ft) for name, ft in _field_types(t).items()})
    raise TypeError(f"no JSON schema for the field type {t!r}")


@dataclass(frozen=True)
class JsonRecord:
    """A promptdrive.* topic's messages: the `head` fields (the frame's number and time, which the reader's Frame
    holds itself), then the fields of `body`, the dataclass the reader makes of a message."""

    body: type
    head: tuple[tuple[str, type], ...] = ()
    # The schema's `required` order where it differs from the message's (the schema as version 2 registered it).
    required_order: tuple[str, ...] = ()

    def schema(self) -> dict:
        out = _obj({**{name: json_schema(t) for name, t in self.head},
                    **{name: json_schema(t) for name, t in _field_types(self.body).items()}})
        if self.required_order:
            if sorted(self.required_order) != sorted(out["required"]):
                raise ValueError(f"{self.body.__name__}: required_order names other fields than the record's")
            out["required"] = list(self.required_order)
        return out


_FRAME = (("frame", int),)  # the frame's number within the route

RECORDS: dict[str, JsonRecord] = {
    "promptdrive.EgoState": JsonRecord(EgoFrame, (("frame", int), ("time", float))),  # time [s] since the start
    "promptdrive.RoutePlan": JsonRecord(RouteFrame, _FRAME),
    "promptdrive.Objects": JsonRecord(ObjectsFrame, _FRAME),
    "promptdrive.Affordances": JsonRecord(Affordances, _FRAME),
    # Version 2 appended cause_distance to the messages but listed it before emergency in the schema; both kept, so
    # the same route still gives the same bytes.
    "promptdrive.ExpertDecision": JsonRecord(ExpertFrame, _FRAME, required_order=(
        "frame", "reason", "target_speed", "blocker_id", "aim", "cause", "cause_distance", "emergency", "control")),
    "promptdrive.AgentOutput": JsonRecord(AgentFrame, _FRAME),
    "promptdrive.Waypoints": JsonRecord(WaypointsFrame, _FRAME),
    "promptdrive.Infraction": JsonRecord(Infraction),
    "promptdrive.RouteSummary": JsonRecord(RouteSummary),
}

_TIME = _obj({"sec": _INT, "nsec": _INT})
_VEC3 = _obj({"x": _NUM, "y": _NUM, "z": _NUM})
_QUAT = _obj({"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
_POSE = _obj({"position": _VEC3, "orientation": _QUAT})
_COLOR = _obj({"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})

SCHEMAS: dict[str, dict] = {
    # Foxglove's own (the subset of their fields the log writes).
    "foxglove.PoseInFrame": _obj({"timestamp": _TIME, "frame_id": _STR, "pose": _POSE}),
    "foxglove.FrameTransform": _obj({"timestamp": _TIME, "parent_frame_id": _STR, "child_frame_id": _STR,
                                     "translation": _VEC3, "rotation": _QUAT}),
    "foxglove.LocationFix": _obj({"timestamp": _TIME, "frame_id": _STR, "latitude": _NUM, "longitude": _NUM,
                                  "altitude": _NUM, "position_covariance": {"type": "array", "items": _NUM},
                                  "position_covariance_type": _INT}),
    "foxglove.SceneUpdate": _obj({
        "deletions": {"type": "array"},
        "entities": {"type": "array", "items": _obj({
            "timestamp": _TIME, "frame_id": _STR, "id": _STR, "lifetime": _TIME, "frame_locked": _BOOL,
            "metadata": {"type": "array", "items": _obj({"key": _STR, "value": _STR})},
            "arrows": {"type": "array"},  # Foxglove's schema requires every primitive list; the log's stay empty
            "cubes": {"type": "array", "items": _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})},
            "spheres": {"type": "array"}, "cylinders": {"type": "array"},
            "lines": {"type": "array", "items": _obj({
                "type": _INT, "pose": _POSE, "thickness": _NUM, "scale_invariant": _BOOL,
                "points": {"type": "array", "items": _VEC3}, "color": _COLOR,
                "colors": {"type": "array", "items": _COLOR}, "indices": {"type": "array", "items": _INT}},
                required=False)},
            "triangles": {"type": "array"}, "texts": {"type": "array"}, "models": {"type": "array"},
        }, required=False)},
    }),
    **{name: record.schema() for name, record in RECORDS.items()},
}


def schema_bytes(name: str) -> bytes:
    return json.dumps({"title": name, **SCHEMAS[name]}, sort_keys=True, separators=(",", ":")).encode()


def rounded(v: float, digits: int = 3) -> float:
    """A number as the log writes it: a Python float (not numpy's) at `digits` decimals (mm for metres)."""
    return round(float(v), digits)


def _record_of(topic: str) -> JsonRecord:
    return RECORDS[SCHEMA_OF_TOPIC[topic]]


def to_message(topic: str, body, **head) -> dict:
    """The JSON message of a promptdrive.* topic: `head` (the frame number, and its time on /ego/state) then the
    body record's fields, in the record's order."""
    record = _record_of(topic)
    if type(body) is not record.body or head.keys() != {name for name, _ in record.head}:
        raise TypeError(f"{topic} holds {', '.join(n for n, _ in record.head) or 'no head'} and a "
                        f"{record.body.__name__}, not {', '.join(head) or 'no head'} and a {type(body).__name__}")
    return {**{name: head[name] for name, _ in record.head}, **_encoder(record.body)(body)}


def from_message(topic: str, message: dict):
    """The body record of a promptdrive.* topic's message: its fields taken by name, so the fields a newer writer
    appends are ignored (docs/log-format.md); KeyError when one of its own is missing."""
    return _decoder(_record_of(topic).body)(message)


def _value_encoder(t) -> Callable | None:
    """How a field's value becomes JSON: None when it already is JSON (numbers, strings, lists of them, dicts)."""
    if (inner := _optional_of(t)) is not None:
        enc = _value_encoder(inner)
        return None if enc is None else (lambda v: None if v is None else enc(v))
    if get_origin(t) is list:
        enc = _value_encoder(get_args(t)[0])
        return None if enc is None else (lambda v: [enc(x) for x in v])
    if _is_record(t):
        return _encoder(t)
    return None


@cache
def _encoder(cls: type) -> Callable[[Any], dict]:
    """A record (dataclass or TypedDict) as a JSON object, its fields in their declared order."""
    parts = [(name, _value_encoder(t)) for name, t in _field_types(cls).items()]
    if is_typeddict(cls):
        return lambda v: {name: v[name] if enc is None else enc(v[name]) for name, enc in parts}
    return lambda v: {name: getattr(v, name) if enc is None else enc(getattr(v, name)) for name, enc in parts}


def _value_decoder(t) -> Callable | None:
    """How a field's record is made of its JSON: None to keep the JSON as it is. A TypedDict stays a dict, of its
    own fields only."""
    if (inner := _optional_of(t)) is not None:
        dec = _value_decoder(inner)
        return None if dec is None else (lambda v: None if v is None else dec(v))
    if get_origin(t) is list:
        dec = _value_decoder(get_args(t)[0])
        return None if dec is None else (lambda v: [dec(x) for x in v])
    if _is_record(t):
        return _decoder(t)
    return None


@cache
def _decoder(cls: type) -> Callable[[dict], Any]:
    """A record made of its JSON: its fields by name (KeyError for a missing one), but a field with a default (one
    appended within the log's version, as ExpertFrame.control) takes the default where a message lacks it."""
    if is_typeddict(cls):
        return _encoder(cls)  # a dict of the declared fields, in their order
    types = _field_types(cls)
    defaulted = {f.name for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING}
    required = tuple(name for name in types if name not in defaulted)
    optional = tuple(name for name in types if name in defaulted)
    nested = tuple((name, dec) for name, t in types.items() if (dec := _value_decoder(t)) is not None)

    def decode(message: dict):
        values = {name: message[name] for name in required}
        values.update((name, message[name]) for name in optional if name in message)
        for name, dec in nested:
            if name in values:
                values[name] = dec(values[name])
        return cls(**values)

    return decode


# --- the typed frame the reader yields -----------------------------------------------------------------------------
@dataclass
class Frame:
    """One recorded frame of a route, everything a template could want (sensors come with the sensor topics)."""

    run: str
    route: int
    town: str
    simulator: str
    seed: int
    weather: str
    index: int  # frame number within the route
    time: float  # [s] since the route started
    log_time_ns: int  # the MCAP log time of the frame's messages [ns] (joins a corpus row to its messages)
    ego: EgoFrame
    plan: RouteFrame
    objects: list[ObjectFrame]
    affordances: Affordances
    reason: str  # the expert's own note on its binding constraint (the descriptor writes its reasons from `cause`)
    cause: str  # what bounds the expert's target speed (definitions.CAUSES)
    cause_distance: float | None  # [m] front bumper to where the cause applies, as the expert planned it
    blocker_id: str  # the actor the expert follows or yields to ("" if none)
    waypoints: list[list[float]]  # 4 future ego positions at 0.5 s spacing, ego frame [m]
    waypoints_valid: int  # how many of them lie before the route's end (the rest repeat the last pose)
    infractions: list[dict] = field(default_factory=list)  # infractions from this frame until the next one
    camera_jpeg: bytes | None = None  # the 160×704 front camera (three 60° views side by side), JPEG
    range_cm: np.ndarray | None = None  # (beams, azimuths) uint16 LiDAR ranges [cm], 0 = no return
    # Recovery data: the frame lies inside a perturbation episode (the route's `perturbation` metadata), so the
    # control applied from it was not its label.
    perturbed: bool = False
