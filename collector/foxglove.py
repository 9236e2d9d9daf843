"""The log's Foxglove views: the ego's pose, the transforms, the GPS fix and the objects as cubes (Foxglove's JSON
schemas), the dense route as a line, and the sensors as Foxglove's protobuf messages (docs/log-format.md), so a
log opens in Foxglove. What a frame means is in the promptdrive.* records; these only show it."""

from __future__ import annotations

import math

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp

from .logformat import (
    EGO_FRAME, TOPIC_CAMERA, TOPIC_CAMERA_CALIBRATION, TOPIC_GPS, TOPIC_LIDAR, TOPIC_POINTS, TOPIC_POSE, TOPIC_SCENE,
    TOPIC_TF, WORLD_FRAME, rounded,
)
from .routes import Route
from .sensors.rig import SensorFrame
from .world import Actor, EgoState

CLASS_COLOURS = {  # RGBA of each object class's cube
    "car": (0.2, 0.4, 0.9, 0.8), "truck": (0.6, 0.3, 0.8, 0.8), "bus": (0.9, 0.6, 0.1, 0.8),
    "bicycle": (0.1, 0.8, 0.3, 0.8), "motorcycle": (0.1, 0.7, 0.7, 0.8), "pedestrian": (0.95, 0.2, 0.2, 0.9),
    "static": (0.5, 0.5, 0.5, 0.9),
}
CUBE_LIFETIME_NS = 600_000_000  # how long Foxglove shows a cube (frames are 0.5 s apart at 2 Hz)
ROUTE_LINE_EVERY = 2  # every other dense route point (1 m apart) draws the route's line
PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")  # a SceneEntity's
CAMERA_IMAGE_FRAME = "camera_front"  # /camera/front's frame: the centre camera's optical frame


def stamp(t: float) -> dict:
    """A JSON Foxglove time of `t` [s]."""
    ns = int(round(t * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def yaw_quaternion(yaw: float) -> dict:
    return {"x": 0.0, "y": 0.0, "z": rounded(math.sin(yaw / 2), 6), "w": rounded(math.cos(yaw / 2), 6)}


def frame_views(t: float, ego: EgoState, latitude: float, longitude: float, actors: list[Actor]) -> dict:
    """A frame's Foxglove messages by topic: the ego's pose, the map -> ego transform, the GPS fix, the cubes."""
    pose = {"position": {"x": rounded(ego.x), "y": rounded(ego.y), "z": 0.0}, "orientation": yaw_quaternion(ego.yaw)}
    return {
        TOPIC_POSE: {"timestamp": stamp(t), "frame_id": WORLD_FRAME, "pose": pose},
        TOPIC_TF: {"timestamp": stamp(t), "parent_frame_id": WORLD_FRAME, "child_frame_id": EGO_FRAME,
                   "translation": pose["position"], "rotation": pose["orientation"]},
        TOPIC_GPS: {"timestamp": stamp(t), "frame_id": EGO_FRAME, "latitude": round(latitude, 9),
                    "longitude": round(longitude, 9), "altitude": 0.0, "position_covariance": [0.0] * 9,
                    "position_covariance_type": 0},
        TOPIC_SCENE: {"deletions": [], "entities": [_cube(a, t) for a in actors]},
    }


def _cube(a: Actor, t: float) -> dict:
    r, g, b, alpha = CLASS_COLOURS[a.cls]
    return _entity(t, a.id, CUBE_LIFETIME_NS, False, [{"key": "class", "value": a.cls}], cubes=[{
        "pose": {"position": {"x": rounded(a.x), "y": rounded(a.y), "z": rounded(a.height / 2)},
                 "orientation": yaw_quaternion(a.yaw)},
        "size": {"x": rounded(a.length, 2), "y": rounded(a.width, 2), "z": rounded(a.height, 2)},
        "color": {"r": r, "g": g, "b": b, "a": alpha}}])


def route_line(route: Route) -> dict:
    """/map/route at t = 0: the dense route as a green line in the map frame."""
    line = [{"x": rounded(p[0]), "y": rounded(p[1]), "z": 0.0} for p in route.dense[::ROUTE_LINE_EVERY]]
    return {"deletions": [], "entities": [_entity(0.0, "route", 0, True, [], lines=[{
        "type": 0, "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": yaw_quaternion(0.0)},
        "thickness": 0.3, "scale_invariant": False, "points": line, "color": {"r": 0.1, "g": 0.9, "b": 0.2, "a": 0.8},
        "colors": [], "indices": []}])]}


def _entity(t: float, entity_id: str, lifetime_ns: int, frame_locked: bool, metadata: list, **primitives) -> dict:
    """A SceneEntity as Foxglove's schema has it: every primitive list written (its schema requires them all),
    empty where the entity draws none."""
    return {"timestamp": stamp(t), "frame_id": WORLD_FRAME, "id": entity_id,
            "lifetime": {"sec": 0, "nsec": lifetime_ns}, "frame_locked": frame_locked, "metadata": metadata,
            **{k: primitives.get(k, []) for k in PRIMITIVES}}


# --- sensors (protobuf) ----------------------------------------------------------------------------------------------

def _proto_time(t: float) -> Timestamp:
    ns = int(round(t * 1e9))
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def sensor_messages(t: float, shot: SensorFrame, viewable: bool) -> dict:
    """A frame's sensor messages by topic: the camera's JPEG, the LiDAR's range image, and with `viewable` its
    points (what Foxglove draws; the range image holds the same)."""
    msgs = {}
    at = _proto_time(t)
    if shot.jpeg is not None:
        msgs[TOPIC_CAMERA] = CompressedImage(timestamp=at, frame_id=CAMERA_IMAGE_FRAME, data=shot.jpeg,
                                             format="jpeg")
    if shot.range_cm is not None:
        beams, azimuths = shot.range_cm.shape
        msgs[TOPIC_LIDAR] = RawImage(timestamp=at, frame_id="lidar", width=azimuths, height=beams,
                                     encoding="mono16", step=2 * azimuths,
                                     data=shot.range_cm.astype("<u2").tobytes())
        if viewable:
            fields = [PackedElementField(name=n, offset=4 * k, type=PackedElementField.FLOAT32)
                      for k, n in enumerate("xyz")]
            msgs[TOPIC_POINTS] = PointCloud(timestamp=at, frame_id=EGO_FRAME, point_stride=12, fields=fields,
                                            data=shot.points.astype("<f4").tobytes())
    return msgs


def static_sensor_messages(calibration: dict) -> list[tuple]:
    """(topic, time, message) at t = 0: the ego -> sensor transforms (they never move) and the camera calibrations.
    `calibration`: the rig's (SensorRig.calibration).

    /camera/front is the three views side by side. Each view's calibration is in that image's pixels (its width,
    its principal point shifted by the view's first column), so each view is placed (its optical frame in /tf) and
    projects into the image; it is exact within its own columns. The image's own frame, `camera_front`, is the
    centre camera's, and its calibration comes last: Foxglove's Image and 3D panels take a calibration topic's
    latest message."""
    out = []
    rig = calibration.get("camera")
    if rig:
        size = (rig["image_width"], rig["image_height"])
        for cam in rig["cameras"]:
            frame_id = f"camera_{cam['name']}"
            out.append((TOPIC_CAMERA_CALIBRATION, 0.0, _camera_calibration(frame_id, cam, size)))
            # Optical frame: z forward, x right, y down, turned by the camera's yaw about the ego's z axis.
            out.append((TOPIC_TF, 0.0, _transform(EGO_FRAME, frame_id, cam["position"], _optical(cam["yaw_deg"]))))
        centre = min(rig["cameras"], key=lambda c: abs(c["yaw_deg"]))
        out.append((TOPIC_TF, 0.0, _transform(EGO_FRAME, CAMERA_IMAGE_FRAME, centre["position"],
                                              _optical(centre["yaw_deg"]))))
        out.append((TOPIC_CAMERA_CALIBRATION, 0.0, _camera_calibration(CAMERA_IMAGE_FRAME, centre, size)))
    lidar = calibration.get("lidar")
    if lidar:
        out.append((TOPIC_TF, 0.0, _transform(EGO_FRAME, "lidar", [lidar["x"], lidar["y"], lidar["z"]],
                                              [0.0, 0.0, 0.0, 1.0])))
    return out


def _camera_calibration(frame_id: str, cam: dict, size: tuple[int, int]) -> CameraCalibration:
    """A view's pinhole model in the combined image's pixels."""
    fx, fy, cx, cy = cam["fx"], cam["fy"], cam["column_offset"] + cam["cx"], cam["cy"]
    return CameraCalibration(timestamp=_proto_time(0.0), frame_id=frame_id, width=size[0], height=size[1],
                             distortion_model="plumb_bob", D=[0.0] * 5, K=[fx, 0, cx, 0, fy, cy, 0, 0, 1],
                             R=[1, 0, 0, 0, 1, 0, 0, 0, 1], P=[fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0])


def _transform(parent: str, child: str, xyz: list[float], q: list[float]) -> dict:
    return {"timestamp": stamp(0.0), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": xyz[0], "y": xyz[1], "z": xyz[2]},
            "rotation": {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}}


def _optical(yaw_deg: float) -> list[float]:
    """Quaternion (x, y, z, w) of an optical frame (z fwd, x right, y down) yawed by `yaw_deg` in the ego frame."""
    yaw = math.radians(yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    # Columns: the optical x, y, z axes in the ego frame.
    m = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return [round(v, 9) for v in (x, y, z, w)]
