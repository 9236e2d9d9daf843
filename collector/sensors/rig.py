"""The sensor rig of a route: which sensors run, what they see, and their calibration for the log."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from promptdrive.common.definitions import light_colour

from ..geometry import world_to_ego, wrap_angle
from ..roadmap import RoadMap
from ..world import Actor, EgoState
from .camera import CLASS_COLOURS, IMAGE_HEIGHT, IMAGE_WIDTH, LAMP_COLOURS, Box, CameraRig
from .codecs import LidarSpec, decode_ranges, encode_ranges, points_from_ranges
from .lidar import cast
from .scene import town_raster
from .weather import PRESETS, Weather

SENSOR_CHOICES = ("none", "camera", "lidar", "all")
JPEG_QUALITY = 85
VIEW_RADIUS = 60.0  # [m] boxes farther than this are not drawn (the backends report 50 m)
# Traffic-light heads and stop-sign plates on their posts (the posts themselves are the map's props). A post's yaw
# is its approach's direction of travel: the plate's face and the head's lamps are turned to that approach (the
# lamps also to its lane, for the car waiting at the line beside the post); another road's are seen dark.
LIGHT_HEAD = (0.35, 0.35, 0.9, 2.4)  # [m] length, width, height, bottom above the ground
HEAD_HOUSING = (45, 45, 45)  # BGR
STOP_PLATE = (0.08, 0.75, 0.75, 1.7)
STOP_RED = (40, 30, 200)  # BGR, the plate's face; its back and edges are grey
PLATE_BACK = (150, 150, 150)
# What the camera draws changed in a way a trained encoder sees; recorded in the camera's calibration.
# 2 (2026-12-25): lamps on the approach's and its lane's faces (they shone on every side); the plate in front of
# its post (inside it, the post hid the plate's face), red on its face only.
SCENE_VERSION = 2


@dataclass
class SensorFrame:
    jpeg: bytes | None  # the 160×704 camera image, JPEG
    range_cm: np.ndarray | None  # (beams, azimuths) uint16 LiDAR ranges [cm], 0 = no return
    points: np.ndarray | None  # (N, 3) float32 ego-frame points decoded from range_cm, when asked for


class SensorRig:
    def __init__(self, sensors: str = "all", lidar: LidarSpec | None = None):
        if sensors not in SENSOR_CHOICES:
            raise ValueError(f"sensors {sensors!r}: expected one of {', '.join(SENSOR_CHOICES)}")
        self.camera_on = sensors in ("camera", "all")
        self.lidar_on = sensors in ("lidar", "all")
        self.camera = CameraRig() if self.camera_on else None
        self.lidar = lidar or LidarSpec()

    @property
    def enabled(self) -> bool:
        return self.camera_on or self.lidar_on

    def calibration(self) -> dict:
        """Intrinsics and extrinsics of every sensor, for the log's metadata (ego frame: x fwd, y left, z up)."""
        out: dict = {}
        if self.camera_on:
            out["camera"] = {"image_height": IMAGE_HEIGHT, "image_width": IMAGE_WIDTH, "format": "jpeg",
                             "scene_version": SCENE_VERSION, "cameras": [c.calibration() for c in self.camera.cameras]}
        if self.lidar_on:
            out["lidar"] = self.lidar.calibration()
        return out

    def capture(self, roadmap: RoadMap, ego: EgoState, actors: list[Actor], light_states: dict[str, str],
                weather: Weather | str, seed: int, frame: int, points: bool = False) -> SensorFrame:
        """Render every enabled sensor; `points` also decodes the LiDAR into ego-frame points (for viewers)."""
        weather = PRESETS[weather] if isinstance(weather, str) else weather
        near = [a for a in actors if math.hypot(a.x - ego.x, a.y - ego.y) <= VIEW_RADIUS]
        jpeg = range_cm = cloud = None
        if self.camera_on:
            boxes = scene_boxes(near, ego, light_states)
            raster = town_raster(roadmap, weather.road_darkening)
            img = self.camera.render(raster, ego.x, ego.y, ego.yaw, boxes, weather, variant=seed + frame)
            ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            jpeg = buf.tobytes()
        if self.lidar_on:
            boxes = lidar_boxes(near, ego)
            rng = np.random.default_rng([seed, frame])
            ranges = cast(self.lidar, boxes, dropout=weather.lidar_dropout, noise_std=weather.lidar_noise_m, rng=rng)
            range_cm = encode_ranges(ranges)
            if points:
                cloud = points_from_ranges(self.lidar, decode_ranges(range_cm))
        return SensorFrame(jpeg, range_cm, cloud)


def _ego_box(a: Actor, ego: EgoState) -> tuple[float, float, float]:
    (x, y), = world_to_ego((a.x, a.y), ego.x, ego.y, ego.yaw)
    return float(x), float(y), wrap_angle(a.yaw - ego.yaw)


def scene_boxes(actors: list[Actor], ego: EgoState, light_states: dict[str, str]) -> list[Box]:
    """Boxes the camera draws: every actor, plus light heads (in their state's colour) and stop-sign plates."""
    boxes = []
    for a in actors:
        x, y, yaw = _ego_box(a, ego)
        boxes.append(Box(x, y, yaw, a.length, a.width, a.height, 0.0, CLASS_COLOURS[a.cls]))
        if a.id.startswith("tl_pole:"):
            lamp = LAMP_COLOURS[light_colour(light_states.get(a.id, "")) or "off"]
            l, w, h, z0 = LIGHT_HEAD
            boxes.append(Box(x, y, yaw, l, w, h, z0, HEAD_HOUSING, lamp=lamp))
        elif a.id.startswith("stop_post:"):
            l, w, h, z0 = STOP_PLATE
            ahead = a.length / 2 + l / 2 + 0.01  # [m] towards the approach, before the post's face
            boxes.append(Box(x - ahead * math.cos(yaw), y - ahead * math.sin(yaw), yaw, l, w, h, z0, PLATE_BACK,
                             face=STOP_RED))
    return boxes


def lidar_boxes(actors: list[Actor], ego: EgoState) -> np.ndarray:
    """(N, 6) ego-frame boxes standing on the ground: x, y, yaw, length, width, height."""
    if not actors:
        return np.zeros((0, 6))
    return np.array([(*_ego_box(a, ego), a.length, a.width, a.height) for a in actors], dtype=np.float64)
