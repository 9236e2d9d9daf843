"""The front camera: three 60° pinhole cameras on the roof, yawed +60° (left), 0°, −60° (right), rendered side by
side into one 160×704 image (the paper's 3×160×704).

The ground comes from the town raster through per-camera ground-plane tables precomputed once (a ray per pixel to
z = 0), so a frame's ground is one cv2.remap. Everyone else is a shaded 3-D box, drawn farthest first.
Camera frame (OpenCV): x right, y down, z forward; pixel centres at integer coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .scene import TERRAIN, TownRaster
from .weather import Weather

IMAGE_HEIGHT = 160  # [px]
IMAGE_WIDTH = 704  # [px]
CAMERA_X = 1.3  # [m] ahead of the ego's centre
CAMERA_Z = 2.3  # [m] above the ground
CAMERA_YAWS_DEG = (60.0, 0.0, -60.0)  # left, centre, right: the image's order
CAMERA_NAMES = ("left", "centre", "right")
HFOV_DEG = 60.0
NEAR = 0.1  # [m] near clipping plane
GROUND_RANGE = 150.0  # [m] farther ground is drawn as haze
SUN_AZIMUTH_DEG = 135.0  # world frame, for box shading
HEADLIGHT_RANGE = 35.0  # [m]
HEADLIGHT_HALF_ANGLE_DEG = 28.0
RAIN_VARIANTS = 8  # precomputed streak overlays, picked per frame

# Box colours per class (BGR).
CLASS_COLOURS = {
    "car": (190, 110, 40), "truck": (140, 60, 130), "bus": (30, 140, 230), "bicycle": (60, 170, 60),
    "motorcycle": (170, 170, 30), "pedestrian": (60, 60, 220), "static": (120, 120, 125), "ego": (90, 90, 90),
}
LAMP_COLOURS = {"red": (30, 30, 255), "yellow": (20, 200, 255), "green": (60, 230, 40), "off": (40, 40, 40)}

# The 8 corners of a unit box (x forward, y left, z up) and its 5 drawable faces (the bottom is never seen).
_CORNERS = np.array([[sx, sy, sz] for sz in (0.0, 1.0) for sx, sy in ((0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5),
                                                                     (0.5, -0.5))])
# Box faces as corner indices: top, front, left, back, right.
_FACES = np.array([[4, 5, 6, 7], [0, 3, 7, 4], [1, 0, 4, 5], [2, 1, 5, 6], [3, 2, 6, 7]])
_FACE_NORMALS = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0]], dtype=np.float64)
_BACK_FACE = 3  # the -x face
_LAMP_FACES = [_BACK_FACE, 2]  # a lamp's: the -x face and the +y face


@dataclass(frozen=True)
class Box:
    """Something to draw, in the ego frame: a box standing at height z0."""

    x: float
    y: float
    yaw: float
    length: float
    width: float
    height: float
    z0: float
    colour: tuple[int, int, int]  # BGR
    emissive: bool = False  # every face in its own colour: not shaded, not graded by the weather
    # A lamp: the colour its back face (-x, turned to the traffic that drives along the box's yaw) and its left face
    # (+y, towards that traffic's lane from a head on the right kerb: what a car waiting at the line sees) shine
    # with, unshaded; the other faces are the housing, `colour`, shaded as any box.
    lamp: tuple[int, int, int] | None = None
    face: tuple[int, int, int] | None = None  # the back face's (-x) own colour, shaded as the rest: a sign's face


@dataclass(frozen=True)
class PinholeCamera:
    name: str
    yaw: float  # [rad] about the ego's z axis, positive to the left
    col0: int  # first column of this camera in the combined image
    width: int  # [px]
    fx: float  # [px]
    fy: float
    cx: float  # [px] in this camera's own columns
    cy: float

    def to_camera(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) ego-frame points in this camera's OpenCV frame."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy, dz = p[..., 0] - CAMERA_X, p[..., 1], p[..., 2] - CAMERA_Z
        forward, left = c * dx + s * dy, -s * dx + c * dy
        return np.stack([-left, -dz, forward], axis=-1)

    def project(self, p: np.ndarray, local: bool = False) -> np.ndarray:
        """(..., 3) ego-frame points -> (..., 2) pixel (u, v) in the combined image, or in this camera's own
        columns with `local`; valid where the depth exceeds NEAR."""
        q = self.to_camera(p)
        z = np.maximum(q[..., 2], NEAR)
        u0 = 0.0 if local else self.col0
        return np.stack([u0 + self.cx + self.fx * q[..., 0] / z, self.cy + self.fy * q[..., 1] / z], axis=-1)

    def calibration(self) -> dict:
        c, s = math.cos(self.yaw / 2), math.sin(self.yaw / 2)
        return {"name": self.name, "yaw_deg": math.degrees(self.yaw), "column_offset": self.col0,
                "width": self.width, "height": IMAGE_HEIGHT, "fx": self.fx, "fy": self.fy, "cx": self.cx,
                "cy": self.cy, "position": [CAMERA_X, 0.0, CAMERA_Z], "rotation_xyzw": [0.0, 0.0, s, c]}


def make_cameras() -> tuple[PinholeCamera, ...]:
    """Three cameras sharing the 704 columns (235, 234, 235): each spans exactly 60° of a 704/3-px-wide image."""
    span = IMAGE_WIDTH / 3
    f = (span / 2) / math.tan(math.radians(HFOV_DEG / 2))
    cams = []
    for k, (name, yaw) in enumerate(zip(CAMERA_NAMES, CAMERA_YAWS_DEG)):
        col0, col1 = round(k * span), round((k + 1) * span)
        cams.append(PinholeCamera(name, math.radians(yaw), col0, col1 - col0, f, f, (k + 0.5) * span - col0 - 0.5,
                                  IMAGE_HEIGHT / 2 - 0.5))
    return tuple(cams)


@dataclass
class CameraRig:
    """Renders the combined image. Tables that depend only on the geometry (or a weather) are built once."""

    cameras: tuple[PinholeCamera, ...] = field(default_factory=make_cameras)

    def __post_init__(self) -> None:
        h, w = IMAGE_HEIGHT, IMAGE_WIDTH
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        ray = np.zeros((h, w, 3))
        for cam in self.cameras:
            cols = slice(cam.col0, cam.col0 + cam.width)
            x = (u[:, cols] - cam.col0 - cam.cx) / cam.fx  # right
            y = (v[:, cols] - cam.cy) / cam.fy  # down
            c, s = math.cos(cam.yaw), math.sin(cam.yaw)
            # Camera (right, down, forward=1) -> ego (forward, left, up).
            ray[:, cols, 0] = c * 1.0 - s * (-x)
            ray[:, cols, 1] = s * 1.0 + c * (-x)
            ray[:, cols, 2] = -y
        down = ray[..., 2] < -1e-6
        t = np.where(down, CAMERA_Z / np.maximum(-ray[..., 2], 1e-9), np.inf)
        gx, gy = CAMERA_X + t * ray[..., 0], t * ray[..., 1]
        depth = t * np.linalg.norm(ray, axis=-1)
        self.ground = down & (depth < GROUND_RANGE)
        self.first_ground_row = int(np.argmax(self.ground.any(axis=1)))
        rows = slice(self.first_ground_row, h)
        # Ego-frame ground point of each pixel as a 2-channel map, so a frame's raster coordinates are one
        # cv2.transform (affine) away.
        self._ground_xy = np.stack([np.where(self.ground, gx, 0.0), np.where(self.ground, gy, 0.0)],
                                   axis=-1)[rows].astype(np.float32)
        self._haze_pixels = np.flatnonzero(~self.ground[rows].reshape(-1))  # below the horizon, beyond the ground
        self.depth = np.where(self.ground, depth, np.inf)
        self.elevation = np.arcsin(np.clip(ray[..., 2] / np.linalg.norm(ray, axis=-1), -1, 1))
        heading = np.arctan2(gy, gx - CAMERA_X)
        lit = self.ground & (np.abs(heading) < math.radians(HEADLIGHT_HALF_ANGLE_DEG)) & (depth < HEADLIGHT_RANGE)
        self._headlight = np.where(lit, np.exp(-depth / 14.0) * (1 - np.abs(heading) / math.radians(
            HEADLIGHT_HALF_ANGLE_DEG)), 0.0)
        self._per_weather: dict[str, dict] = {}

    # --- per-weather tables ------------------------------------------------------------------------------------------
    def _tables(self, weather: Weather) -> dict:
        cached = self._per_weather.get(weather.name)
        if cached is not None:
            return cached
        # Sky: a gradient from the zenith colour to the horizon colour, by elevation; haze below the horizon.
        k = np.clip(self.elevation / math.radians(20.0), 0, 1)[..., None]
        sky = (1 - k) * np.array(weather.sky_horizon) + k * np.array(weather.sky_top)
        background = np.where((self.elevation >= 0)[..., None], sky, np.array(weather.fog_colour)).astype(np.uint8)
        fog = 1.0 - np.exp(-np.where(self.ground, self.depth, 0.0) / weather.visibility)
        lut = weather.lut()
        tables = {
            "background": background,
            # img·(1 − fog) + fog·colour as two saturating uint8 operations.
            "fog_keep": np.repeat(np.round(255 * (1.0 - fog))[..., None], 3, axis=2).astype(np.uint8),
            "fog_add": np.round(fog[..., None] * np.array(weather.fog_colour)).astype(np.uint8),
            "lut": lut,
            "headlight": (self._headlight[..., None] * np.array([150, 170, 180])).astype(np.uint8)
            if weather.headlights else None,
            "rain": [self._streaks(weather, i) for i in range(RAIN_VARIANTS)] if weather.rain_streaks else None,
            "sun": _sun_vector(weather),
        }
        self._per_weather[weather.name] = tables
        return tables

    @staticmethod
    def _streaks(weather: Weather, variant: int) -> np.ndarray:
        rng = np.random.default_rng(1000 + variant)
        overlay = np.zeros((IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
        for _ in range(weather.rain_streaks):
            x, y = rng.uniform(0, IMAGE_WIDTH), rng.uniform(0, IMAGE_HEIGHT)
            length = rng.uniform(6, 16)
            cv2.line(overlay, (int(x), int(y)), (int(x + 0.25 * length), int(y + length)), (70, 70, 70), 1,
                     cv2.LINE_AA)
        return overlay

    # --- one frame ---------------------------------------------------------------------------------------------------
    def render(self, raster: TownRaster, ego_x: float, ego_y: float, ego_yaw: float, boxes: list[Box],
               weather: Weather, variant: int = 0) -> np.ndarray:
        """The combined BGR image (160, 704, 3) of the scene seen from the ego pose."""
        tables = self._tables(weather)
        img = tables["background"].copy()
        # Ground: ego-frame ground points -> world -> raster pixels, one remap.
        c, s = math.cos(ego_yaw), math.sin(ego_yaw)
        inv = 1.0 / raster.res
        to_raster = np.array([[c * inv, -s * inv, (ego_x - raster.x0) * inv],
                              [-s * inv, -c * inv, (raster.y_top - ego_y) * inv]])
        maps = cv2.transform(self._ground_xy, to_raster)
        ground = cv2.remap(raster.image, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=TERRAIN)
        ground.reshape(-1, 3)[self._haze_pixels] = weather.fog_colour
        img[self.first_ground_row :] = ground
        # Fog by depth on the ground, then the weather's colour grade on everything drawn so far.
        img = cv2.add(cv2.multiply(img, tables["fog_keep"], scale=1 / 255), tables["fog_add"])
        img = cv2.LUT(img, tables["lut"])
        if tables["headlight"] is not None:
            img = cv2.add(img, tables["headlight"])
        self._draw_boxes(img, boxes, weather, tables, ego_yaw)
        if tables["rain"] is not None:
            img = cv2.add(img, tables["rain"][variant % RAIN_VARIANTS])
        return img

    def _draw_boxes(self, img: np.ndarray, boxes: list[Box], weather: Weather, tables: dict, ego_yaw: float) -> None:
        if not boxes:
            return
        arr = np.array([(b.x, b.y, b.yaw, b.length, b.width, b.height, b.z0) for b in boxes])
        cy, sy = np.cos(arr[:, 2]), np.sin(arr[:, 2])
        local = _CORNERS[None] * arr[:, None, 3:6]  # (B, 8, 3) scaled
        corners = np.empty_like(local)
        corners[..., 0] = arr[:, None, 0] + cy[:, None] * local[..., 0] - sy[:, None] * local[..., 1]
        corners[..., 1] = arr[:, None, 1] + sy[:, None] * local[..., 0] + cy[:, None] * local[..., 1]
        corners[..., 2] = arr[:, None, 6] + local[..., 2]
        normals = np.empty((len(boxes), 5, 3))
        normals[..., 0] = cy[:, None] * _FACE_NORMALS[:, 0] - sy[:, None] * _FACE_NORMALS[:, 1]
        normals[..., 1] = sy[:, None] * _FACE_NORMALS[:, 0] + cy[:, None] * _FACE_NORMALS[:, 1]
        normals[..., 2] = _FACE_NORMALS[:, 2]
        sun = _rotate(tables["sun"], -ego_yaw)
        shade = np.where(np.arange(5) == 0, 0.75 + 0.25 * max(sun[2], 0.0),
                         0.55 + 0.45 * np.clip(normals @ sun, 0, 1))  # (B, 5)
        # All three cameras sit at one point: facing, distance, shading and fog are the same for each.
        cam_pos = np.array([CAMERA_X, 0.0, CAMERA_Z])
        face_centres = corners[:, _FACES].mean(axis=2)  # (B, 5, 3)
        facing = ((face_centres - cam_pos) * normals).sum(axis=-1) < 0  # (B, 5)
        k = 1.0 - np.exp(-np.linalg.norm(face_centres - cam_pos, axis=-1) / weather.visibility)[..., None]
        base = np.repeat(np.array([b.colour for b in boxes], dtype=np.float64)[:, None, :], 5, axis=1)  # (B, 5, 3)
        for b, box in enumerate(boxes):
            if box.face is not None:
                base[b, _BACK_FACE] = box.face
        lit = np.clip(base * shade[..., None] * (1 - k) + np.array(weather.fog_colour) * k, 0, 255).astype(int)
        graded = tables["lut"][0][lit, np.arange(3)]  # (B, 5, 3) through the weather's colour grade
        emissive = np.array([b.emissive for b in boxes])
        colours = np.where(emissive[:, None, None], base.astype(int), graded)
        for b, box in enumerate(boxes):
            if box.lamp is not None:
                colours[b, _LAMP_FACES] = box.lamp
        # Farthest first; at equal distance in the given order (a light head after the pole it sits on).
        order = np.argsort(-np.linalg.norm(arr[:, :2] - cam_pos[:2], axis=1), kind="stable")
        for cam in self.cameras:
            q = cam.to_camera(corners)  # (B, 8, 3)
            in_front = q[..., 2] > NEAR
            uv = cam.project(corners, local=True)
            visible = in_front.any(axis=1) & ~np.all(in_front & (uv[..., 0] < 0), axis=1) \
                & ~np.all(in_front & (uv[..., 0] > cam.width), axis=1)
            if not visible.any():
                continue
            canvas = np.ascontiguousarray(img[:, cam.col0 : cam.col0 + cam.width])
            fixed = np.round(uv * 16).astype(np.int32)
            for b in order[visible[order]]:
                front_all = in_front[b].all()
                for f in np.flatnonzero(facing[b]):
                    idx = _FACES[f]
                    if front_all or in_front[b, idx].all():
                        pts = fixed[b, idx]
                    else:  # a face crossing the camera plane: clip it, then project
                        poly = _clip_near(q[b, idx])
                        if len(poly) < 3:
                            continue
                        pts = np.round(16 * np.stack([cam.cx + cam.fx * poly[:, 0] / poly[:, 2],
                                                      cam.cy + cam.fy * poly[:, 1] / poly[:, 2]], 1)).astype(np.int32)
                    cv2.fillConvexPoly(canvas, pts, tuple(int(v) for v in colours[b, f]), cv2.LINE_AA, shift=4)
            img[:, cam.col0 : cam.col0 + cam.width] = canvas


def _rotate(v: np.ndarray, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _sun_vector(weather: Weather) -> np.ndarray:
    el, az = math.radians(weather.sun_elevation_deg), math.radians(SUN_AZIMUTH_DEG)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= NEAR."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            t = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out)
