import math

import numpy as np
import pytest

from promptdrive.collector.geometry import (
    box_corners, boxes_overlap, ego_to_world, resample_polyline, world_to_ego, wrap_angle,
)
from promptdrive.collector.vehicle_model import WHEELBASE, BicycleModel
from promptdrive.collector.world import Control, EgoState


def test_world_to_ego_axes_and_round_trip():
    # Ego at (10, 5) facing north: a point 3 m north is 3 m ahead, one 2 m west is 2 m to the left.
    pts = world_to_ego([[10, 8], [8, 5]], 10, 5, math.pi / 2)
    assert pts == pytest.approx(np.array([[3, 0], [0, 2]]), abs=1e-12)
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 2)) * 30
    assert ego_to_world(world_to_ego(p, 4, -7, 2.1), 4, -7, 2.1) == pytest.approx(p)


def test_wrap_angle():
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)


def test_box_overlap_separating_axis():
    a = box_corners(0, 0, 0, 4, 2)
    assert boxes_overlap(a, box_corners(3.9, 0, 0, 4, 2))
    assert not boxes_overlap(a, box_corners(4.1, 0, 0, 4, 2))
    # Rotated 45 degrees: the corner reaches sqrt(2) * 1 along x.
    assert boxes_overlap(a, box_corners(2 + 1.40, 0, math.pi / 4, 2, 2))
    assert not boxes_overlap(a, box_corners(2 + 1.43, 0, math.pi / 4, 2, 2))


def test_resample_polyline_spacing():
    pts = resample_polyline([[0, 0], [10, 0], [10, 5.5]], 1.0)
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert len(pts) == 17 and gaps[:-1] == pytest.approx(1.0) and gaps[-1] == pytest.approx(0.5)


def test_bicycle_model_accelerates_and_circles():
    model = BicycleModel(dt=0.05)
    s = EgoState(0, 0, 0, 0)
    for _ in range(40):
        s = model.step(s, Control(0, 1, 0))
    assert s.y == pytest.approx(0) and s.yaw == pytest.approx(0) and 4 < s.speed < 7
    # Coasting at steady speed with a fixed steer: yaw rate = v cos(beta) tan(delta) / L.
    s = EgoState(0, 0, 0, 5.0)
    s = model.step(s, Control(0.2, 0, 0))
    delta = 0.2 * math.radians(60)
    beta = math.atan(0.5 * math.tan(delta))
    v_mid = (5.0 + s.speed) / 2
    assert s.yaw_rate == pytest.approx(v_mid * math.cos(beta) * math.tan(delta) / WHEELBASE)
    for _ in range(40):
        s = model.step(s, Control(0, 0, 1))
    assert s.speed == 0.0  # brakes to a stop and never reverses
