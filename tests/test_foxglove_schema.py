"""A real log against Foxglove's official JSON Schemas (every foxglove.* JSON topic), the promptdrive.* topics
against the schemas the log registers, and the camera: every frame an image or calibration names is in /tf, and each
view's transform and calibration project a point where the renderer draws it."""

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

jsonschema = pytest.importorskip("jsonschema")

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.logformat import PROTOBUF_TOPICS, SCHEMA_OF_TOPIC

# --- Foxglove's JSON Schemas -------------------------------------------------------------------------------------
# Written from the official definitions: foxglove/foxglove-sdk, schemas/jsonschema/*.json (generated from its
# internal/schemas.ts; also published as foxglove/schemas), as that generator writes them: every field required
# (fields added later as optional are left out here), time {sec >= 0, 0 <= nsec <= 999999999}, duration {sec,
# 0 <= nsec <= 999999999}, uint32 an integer >= 0, enums a oneOf of consts, fixed-length arrays minItems = maxItems.
# No JSON Schema of theirs is installed here (foxglove-schemas-protobuf carries .proto definitions only).

_NUM, _STR, _BOOL = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_UINT32 = {"type": "integer", "minimum": 0}
_BYTES = {"type": "string", "contentEncoding": "base64"}
_NSEC = {"type": "integer", "minimum": 0, "maximum": 999999999}
TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": _NSEC}}
DURATION = {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": _NSEC}}


def message(name: str, fields: dict, optional: dict | None = None) -> dict:
    return {"title": f"foxglove.{name}", "type": "object", "properties": {**fields, **(optional or {})},
            "required": list(fields)}


def enum(name: str, values: list[str]) -> dict:
    return {"title": f"foxglove.{name}", "oneOf": [{"title": v, "const": i} for i, v in enumerate(values)]}


def array(items: dict, length: int | None = None) -> dict:
    out = {"type": "array", "items": items}
    if length is not None:
        out.update(minItems=length, maxItems=length)
    return out


VECTOR3 = message("Vector3", {"x": _NUM, "y": _NUM, "z": _NUM})
POINT3 = message("Point3", {"x": _NUM, "y": _NUM, "z": _NUM})
QUATERNION = message("Quaternion", {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM})
POSE = message("Pose", {"position": VECTOR3, "orientation": QUATERNION})
COLOR = message("Color", {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM})
KEY_VALUE = message("KeyValuePair", {"key": _STR, "value": _STR})
ARROW = message("ArrowPrimitive", {"pose": POSE, "shaft_length": _NUM, "shaft_diameter": _NUM, "head_length": _NUM,
                                   "head_diameter": _NUM, "color": COLOR})
CUBE = message("CubePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
SPHERE = message("SpherePrimitive", {"pose": POSE, "size": VECTOR3, "color": COLOR})
CYLINDER = message("CylinderPrimitive", {"pose": POSE, "size": VECTOR3, "bottom_scale": _NUM, "top_scale": _NUM,
                                         "color": COLOR})
LINE = message("LinePrimitive", {"type": enum("LineType", ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]), "pose": POSE,
                                 "thickness": _NUM, "scale_invariant": _BOOL, "points": array(POINT3),
                                 "color": COLOR, "colors": array(COLOR), "indices": array(_UINT32)})
TRIANGLES = message("TriangleListPrimitive", {"pose": POSE, "points": array(POINT3), "color": COLOR,
                                              "colors": array(COLOR), "indices": array(_UINT32)})
TEXT = message("TextPrimitive", {"pose": POSE, "billboard": _BOOL, "font_size": _NUM, "scale_invariant": _BOOL,
                                 "color": COLOR, "text": _STR})
MODEL = message("ModelPrimitive", {"pose": POSE, "scale": VECTOR3, "color": COLOR, "override_color": _BOOL,
                                   "url": _STR, "media_type": _STR, "data": _BYTES})
SCENE_ENTITY = message("SceneEntity", {
    "timestamp": TIME, "frame_id": _STR, "id": _STR, "lifetime": DURATION, "frame_locked": _BOOL,
    "metadata": array(KEY_VALUE), "arrows": array(ARROW), "cubes": array(CUBE), "spheres": array(SPHERE),
    "cylinders": array(CYLINDER), "lines": array(LINE), "triangles": array(TRIANGLES), "texts": array(TEXT),
    "models": array(MODEL)})
DELETION = message("SceneEntityDeletion", {"timestamp": TIME, "type": enum("SceneEntityDeletionType",
                                                                           ["MATCHING_ID", "ALL"]), "id": _STR})
OFFICIAL = {
    "foxglove.SceneUpdate": message("SceneUpdate", {"deletions": array(DELETION), "entities": array(SCENE_ENTITY)}),
    "foxglove.FrameTransform": message("FrameTransform", {
        "timestamp": TIME, "parent_frame_id": _STR, "child_frame_id": _STR, "translation": VECTOR3,
        "rotation": QUATERNION}),
    "foxglove.PoseInFrame": message("PoseInFrame", {"timestamp": TIME, "frame_id": _STR, "pose": POSE}),
    "foxglove.LocationFix": message("LocationFix", {
        "timestamp": TIME, "frame_id": _STR, "latitude": _NUM, "longitude": _NUM, "altitude": _NUM,
        "position_covariance": array(_NUM, 9),
        "position_covariance_type": enum("PositionCovarianceType", ["UNKNOWN", "APPROXIMATED", "DIAGONAL_KNOWN",
                                                                    "KNOWN"])},
        optional={"heading": _NUM, "velocity": VECTOR3, "color": COLOR, "metadata": array(KEY_VALUE)}),
}

@pytest.fixture(scope="module")
def log(tmp_path_factory):
    out = tmp_path_factory.mktemp("fox") / "run"
    collect(CollectConfig(routes=1, towns=["grid-small-v1"], route_length=100.0, seed=7, sensors="all"), out,
            workers=1, quiet=True)
    return out / "routes" / "route-00000.mcap"


def _messages(path):
    """(topic, schema name, registered schema or None, message) of every message; protobuf ones decoded."""
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    protobuf = {"foxglove.CameraCalibration": CameraCalibration, "foxglove.CompressedImage": CompressedImage}
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                yield channel.topic, schema.name, json.loads(schema.data), json.loads(msg.data)
            elif schema.name in protobuf:
                yield channel.topic, schema.name, None, protobuf[schema.name].FromString(msg.data)


def _problems(schema: dict, message: dict) -> list[str]:
    validator = jsonschema.validators.validator_for(schema)(schema)
    return [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(message)]


def test_the_official_schemas_here_are_valid_json_schemas():
    for schema in OFFICIAL.values():
        jsonschema.validators.validator_for(schema).check_schema(schema)
    # and they refuse what Foxglove's refuse
    fix = {"timestamp": {"sec": 0, "nsec": 10**9}, "frame_id": "ego", "latitude": 0.0, "longitude": 0.0,
           "altitude": 0.0, "position_covariance": [0.0] * 8, "position_covariance_type": 4}
    assert len(_problems(OFFICIAL["foxglove.LocationFix"], fix)) == 3


@pytest.mark.parametrize("name", [
    "foxglove.FrameTransform", "foxglove.PoseInFrame", "foxglove.LocationFix",
    "foxglove.SceneUpdate",
])
def test_every_message_of_a_foxglove_json_topic_matches_foxglove_s_own_schema(log, name):
    seen = 0
    for topic, schema_name, _, msg in _messages(log):
        if schema_name == name:
            seen += 1
            problems = _problems(OFFICIAL[name], msg)
            assert not problems, (topic, problems[:5])
    assert seen > 0


def test_every_foxglove_json_topic_of_the_log_is_checked_above(log):
    names = {SCHEMA_OF_TOPIC[t] for t in SCHEMA_OF_TOPIC if t not in PROTOBUF_TOPICS}
    foxglove = {n for n in names if n.startswith("foxglove.")}
    assert foxglove == set(OFFICIAL)


def test_every_promptdrive_topic_matches_the_schema_it_registers(log):
    seen = set()
    for topic, name, schema, msg in _messages(log):
        if schema is not None and name.startswith("promptdrive."):
            problems = _problems(schema, msg)
            assert not problems, (topic, problems[:5])
            seen.add(topic)
    assert {"/ego/state", "/perception/objects", "/expert/decision", "/route/summary"} <= seen


def _rotate(q: dict, v: np.ndarray) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    return r @ v


def test_every_camera_frame_is_in_tf_and_each_view_projects_where_the_renderer_draws(log):
    from promptdrive.collector.sensors.camera import make_cameras

    tf, calibrations, image_frames, image_size = {}, [], set(), None
    for topic, _, _, msg in _messages(log):
        if topic == "/tf":
            tf[msg["child_frame_id"]] = msg
        elif topic == "/camera/calibration":
            calibrations.append(msg)
        elif topic == "/camera/front":
            image_frames.add(msg.frame_id)
            if image_size is None:
                import cv2

                image = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                image_size = (image.shape[1], image.shape[0])
    assert image_frames == {"camera_front"}
    assert {c.frame_id for c in calibrations} | image_frames <= set(tf)
    for frame in set(tf) - {"ego"}:
        assert tf[frame]["parent_frame_id"] in ("ego", "map")
    # The calibration Foxglove uses (the topic's latest) is the image's: its frame and size.
    assert calibrations[-1].frame_id == "camera_front" and (calibrations[-1].width, calibrations[-1].height) == \
        image_size
    by_frame = {c.frame_id: c for c in calibrations}
    for cam in make_cameras():
        calib, pose = by_frame[f"camera_{cam.name}"], tf[f"camera_{cam.name}"]
        assert (calib.width, calib.height) == image_size
        # Points in the view, 5 to 40 m out, across its field of view and above and below its axis.
        angles = np.radians(np.linspace(-28, 28, 7)) + cam.yaw
        points = np.array([[r * math.cos(a) + 1.3, r * math.sin(a), h] for r in (5.0, 40.0) for a in angles
                           for h in (0.5, 2.3, 4.0)])
        t = np.array([pose["translation"][k] for k in "xyz"])
        in_camera = np.array([_rotate(pose["rotation"], np.eye(3)).T @ (p - t) for p in points])
        k = np.array(calib.K).reshape(3, 3)
        uv = (k @ in_camera.T).T
        uv = uv[:, :2] / uv[:, 2:]
        assert uv == pytest.approx(cam.project(points), abs=1e-3)
        assert (uv[:, 0] >= cam.col0 - 0.5).all() and (uv[:, 0] <= cam.col0 + cam.width - 0.5).all()
    centre = next(c for c in make_cameras() if c.yaw == 0.0)
    assert list(by_frame["camera_front"].K) == list(by_frame[f"camera_{centre.name}"].K)
    assert tf["camera_front"]["rotation"] == tf[f"camera_{centre.name}"]["rotation"]


def test_the_foxglove_layout_names_topics_and_fields_the_log_has(log):
    from pathlib import Path

    layout = json.loads((Path(__file__).parents[1] / "collector" / "foxglove-layout.json").read_text())
    messages = {}
    for topic, _, _, msg in _messages(log):
        messages.setdefault(topic, msg)
    panels = layout["configById"]
    named = {panels["Image!camera"]["imageMode"]["imageTopic"], panels["Image!camera"]["imageMode"]["calibrationTopic"]}
    named |= {t for p in panels.values() for t in p.get("topics", {})} - {"/lidar/points"}  # /lidar/points: --viewable
    assert named <= set(messages), named - set(messages)
    for panel in ("Plot!speed", "Plot!controls"):
        for path in panels[panel]["paths"]:
            topic, field = path["value"].rsplit(".", 1)
            assert isinstance(messages[topic][field], float), path["value"]
    assert layout["configById"]["3D!scene"]["followTf"] == "ego"
