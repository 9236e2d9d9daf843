"""Plane geometry shared by the backends, the expert and the infraction monitor.

World frame: x east, y north, yaw counter-clockwise from +x. Ego frame: x forward, y left. Metres and radians.
"""

from __future__ import annotations

import math

import numpy as np

EARTH_RADIUS = 6378137.0  # [m] for GPS-like coordinates on a local tangent plane at (0, 0), as CARLA does


def wrap_angle(angle: float) -> float:
    """Angle folded into [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def world_to_ego(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """(N, 2) world points expressed in the ego frame of the pose (x, y, yaw)."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = np.asarray(points, dtype=np.float64).reshape(-1, 2) - (x, y)
    return np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c], axis=1)


def ego_to_world(points: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Inverse of :func:`world_to_ego`."""
    c, s = math.cos(yaw), math.sin(yaw)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    return np.stack([x + p[:, 0] * c - p[:, 1] * s, y + p[:, 0] * s + p[:, 1] * c], axis=1)


def box_corners(x: float, y: float, yaw: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of a centred oriented box, counter-clockwise from front-left."""
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    local = ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))
    return np.array([(x + a * c - b * s, y + a * s + b * c) for a, b in local])


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as (4, 2) corners."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        axes = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ axes.T, b @ axes.T
        if np.any((pa.max(axis=0) < pb.min(axis=0)) | (pb.max(axis=0) < pa.min(axis=0))):
            return False
    return True


def resample_polyline(points: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Points every `spacing` metres along a polyline (first and last point kept)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
    pts = pts[keep]
    if len(pts) < 2:
        return pts.copy()
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    samples = np.arange(0.0, arc[-1], spacing)
    if arc[-1] - samples[-1] > 1e-6:
        samples = np.append(samples, arc[-1])
    return np.stack([np.interp(samples, arc, pts[:, 0]), np.interp(samples, arc, pts[:, 1])], axis=1)


def polyline_headings(points: np.ndarray) -> np.ndarray:
    """Heading of each point of a polyline (the last repeats the one before)."""
    d = np.diff(points, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    return np.append(yaw, yaw[-1]) if len(yaw) else np.zeros(len(points))


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances from point p (2,) to segments a→b ((N, 2) each) and the projection parameter t in [0, 1]."""
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), 1e-12)
    t = np.clip(((p - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
    proj = a + ab * t[:, None]
    return np.linalg.norm(proj - p, axis=1), t


def gps_of(x: float, y: float) -> tuple[float, float]:
    """GPS-like (latitude, longitude) [deg] of a world point, equirectangular about (0, 0) as in CARLA's towns."""
    return math.degrees(y / EARTH_RADIUS), math.degrees(x / EARTH_RADIUS)


def world_of_gps(latitude: float, longitude: float) -> tuple[float, float]:
    """The world point [m] of GPS-like coordinates: gps_of's inverse."""
    return math.radians(longitude) * EARTH_RADIUS, math.radians(latitude) * EARTH_RADIUS
