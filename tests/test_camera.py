"""The front camera: pinhole geometry of rendered boxes, the weather presets, the rig's calibration."""

import math

import cv2
import numpy as np
import pytest

from promptdrive.collector.sensors.camera import (
    CAMERA_X, CAMERA_Z, IMAGE_HEIGHT, IMAGE_WIDTH, Box, CameraRig,
)
from promptdrive.collector.sensors.rig import SCENE_VERSION, SensorRig, scene_boxes
from promptdrive.collector.sensors.scene import ASPHALT, TownRaster
from promptdrive.collector.sensors.weather import PRESETS
from promptdrive.collector.world import Actor, EgoState

MAGENTA = (255, 0, 255)  # a colour nothing else in the scene has
CLEAR = PRESETS["clear_noon"]


@pytest.fixture(scope="module")
def rig():
    return CameraRig()


@pytest.fixture(scope="module")
def flat():
    """A plain asphalt plane 200 m square around the origin."""
    return TownRaster(np.full((800, 800, 3), ASPHALT, np.uint8), x0=-100.0, y_top=100.0, res=0.25)


def magenta_extent(img):
    mask = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] > 200)
    rows, cols = np.nonzero(mask)
    return rows.min(), rows.max(), cols.min(), cols.max()


def test_three_cameras_share_the_width_at_60_degrees_each(rig):
    cams = rig.cameras
    assert [c.name for c in cams] == ["left", "centre", "right"]
    assert sum(c.width for c in cams) == IMAGE_WIDTH and cams[1].col0 == cams[0].width
    for c in cams:
        # The outer pixel edges of each camera are 30 degrees off its axis.
        half = (IMAGE_WIDTH / 3) / 2
        assert math.degrees(math.atan(half / c.fx)) == pytest.approx(30.0)
    assert math.degrees(cams[0].yaw) == pytest.approx(60.0) and math.degrees(cams[2].yaw) == pytest.approx(-60.0)


def test_box_ahead_is_centred_in_the_middle_camera_where_the_pinhole_model_puts_it(rig, flat):
    length, width, height, ahead = 4.6, 2.0, 1.5, 20.0
    box = Box(CAMERA_X + ahead, 0.0, 0.0, length, width, height, 0.0, MAGENTA, emissive=True)
    img = rig.render(flat, 0.0, 0.0, 0.0, [box], CLEAR)
    assert img.shape == (IMAGE_HEIGHT, IMAGE_WIDTH, 3)
    top, bottom, left, right = magenta_extent(img)
    cam = rig.cameras[1]
    near, far = ahead - length / 2, ahead + length / 2
    u_left = cam.col0 + cam.cx - cam.fx * (width / 2) / near
    u_right = cam.col0 + cam.cx + cam.fx * (width / 2) / near
    v_bottom = cam.cy + cam.fy * CAMERA_Z / near  # ground contact of the rear face
    v_top = cam.cy + cam.fy * (CAMERA_Z - height) / far  # far edge of the roof (the camera looks down on it)
    assert (left, right) == (pytest.approx(u_left, abs=2), pytest.approx(u_right, abs=2))
    assert (top, bottom) == (pytest.approx(v_top, abs=2), pytest.approx(v_bottom, abs=2))
    assert (left + right) / 2 == pytest.approx(IMAGE_WIDTH / 2 - 0.5, abs=1)


def test_box_at_60_degrees_left_is_centred_in_the_left_camera(rig, flat):
    bearing, dist = math.radians(60), 20.0
    box = Box(CAMERA_X + dist * math.cos(bearing), dist * math.sin(bearing), bearing, 4.6, 2.0, 1.5, 0.0, MAGENTA,
              emissive=True)
    img = rig.render(flat, 0.0, 0.0, 0.0, [box], CLEAR)
    top, bottom, left, right = magenta_extent(img)
    cam = rig.cameras[0]
    assert right < cam.col0 + cam.width  # wholly in the left camera
    assert (left + right) / 2 == pytest.approx(cam.col0 + cam.cx, abs=1.5)
    assert bottom == pytest.approx(cam.cy + cam.fy * CAMERA_Z / (dist - 2.3), abs=2)


def test_nearer_boxes_hide_farther_ones(rig, flat):
    far = Box(CAMERA_X + 30, 0.0, 0.0, 4.6, 2.0, 1.5, 0.0, (0, 255, 0), emissive=True)
    near = Box(CAMERA_X + 10, 0.0, 0.0, 4.6, 2.0, 3.0, 0.0, MAGENTA, emissive=True)
    for order in ([far, near], [near, far]):
        img = rig.render(flat, 0.0, 0.0, 0.0, order, CLEAR)
        centre = img[90, IMAGE_WIDTH // 2]
        assert tuple(int(v) for v in centre) == MAGENTA


def test_ground_is_cut_from_the_raster_at_the_ego_pose(rig):
    # A white square painted 10 m north of (50, 50): an ego there facing north sees it ahead, facing south it doesn't.
    img = np.full((800, 800, 3), ASPHALT, np.uint8)
    raster = TownRaster(img, x0=0.0, y_top=200.0, res=0.25)
    u, v = raster.pixel_of(50.0, 60.0)
    cv2.rectangle(img, (int(u) - 8, int(v) - 8), (int(u) + 8, int(v) + 8), (255, 255, 255), -1)
    north = rig.render(raster, 50.0, 50.0, math.pi / 2, [], CLEAR)
    south = rig.render(raster, 50.0, 50.0, -math.pi / 2, [], CLEAR)
    row = round(rig.cameras[1].cy + rig.cameras[1].fy * CAMERA_Z / (10 - CAMERA_X))
    assert north[row, IMAGE_WIDTH // 2].min() > 200
    assert south[row:, :].max(axis=2).max() < 200


def test_every_weather_changes_the_image_and_repeats_with_its_seed(rig, flat):
    boxes = [Box(CAMERA_X + 15, 2.0, 0.3, 4.5, 1.8, 1.5, 0.0, (190, 110, 40))]
    clear = rig.render(flat, 0, 0, 0, boxes, CLEAR, variant=3).astype(int)
    for name, weather in PRESETS.items():
        a = rig.render(flat, 0, 0, 0, boxes, weather, variant=3)
        b = rig.render(flat, 0, 0, 0, boxes, weather, variant=3)
        assert np.array_equal(a, b)
        if name != "clear_noon":
            assert np.abs(a.astype(int) - clear).mean() > 4, name
    rain = PRESETS["rain"]
    assert not np.array_equal(rig.render(flat, 0, 0, 0, boxes, rain, 3), rig.render(flat, 0, 0, 0, boxes, rain, 4))
    night = rig.render(flat, 0, 0, 0, [], PRESETS["night"]).astype(int)
    # At night the headlights light the road just ahead more than the road off to the side.
    assert night[140, IMAGE_WIDTH // 2].mean() > night[140, 40].mean() + 20


def test_rain_changes_the_lidar_and_repeats_with_the_seed():
    rig = SensorRig("lidar")
    ego = EgoState(0.0, 0.0, 0.0, 0.0)
    from promptdrive.collector.roadmap import Lane, RoadMap

    roadmap = RoadMap("flat", [Lane("l", np.array([[-60.0, 0.0], [60.0, 0.0]]), 3.2, 10.0)])
    car = [Actor("v1", "car", 15.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0)]
    dry = rig.capture(roadmap, ego, car, {}, "clear_noon", seed=5, frame=0).range_cm
    wet = rig.capture(roadmap, ego, car, {}, "rain", seed=5, frame=0).range_cm
    again = rig.capture(roadmap, ego, car, {}, "rain", seed=5, frame=0).range_cm
    other = rig.capture(roadmap, ego, car, {}, "rain", seed=5, frame=1).range_cm
    assert np.array_equal(wet, again) and not np.array_equal(wet, other)
    lost = ((dry > 0) & (wet == 0)).sum() / (dry > 0).sum()
    assert 0.10 < lost < 0.20  # rain drops 15 % of returns


def test_calibration_describes_every_sensor():
    cal = SensorRig("all").calibration()
    cams = cal["camera"]["cameras"]
    assert [c["column_offset"] for c in cams] == [0, 235, 469] and cal["camera"]["image_width"] == 704
    assert cams[1]["position"] == [CAMERA_X, 0.0, CAMERA_Z]
    assert cal["camera"]["scene_version"] == SCENE_VERSION == 2  # what a trained encoder saw
    lidar = cal["lidar"]
    assert lidar["beams"] == 32 and len(lidar["elevations_deg"]) == 32 and len(lidar["azimuths_deg"]) == 720
    assert lidar["elevations_deg"][0] == pytest.approx(-25.0) and lidar["elevations_deg"][-1] == pytest.approx(5.0)


def _pole(kind: str, x: float, y: float, yaw: float) -> Actor:
    return Actor(f"{kind}:e", "static", x, y, yaw, 0.3, 0.3, 3.0, 0.0)


def _red(img: np.ndarray) -> np.ndarray:
    """Pixels of a lit red lamp or a stop plate: red well above the other channels."""
    b, g, r = (img[..., k].astype(int) for k in range(3))
    return (r > 120) & (r > 2 * g) & (r > 2 * b)


@pytest.mark.parametrize("yaw, right, lit", [(0.0, 4.0, True), (math.pi, 4.0, False), (math.pi / 2, 4.0, True),
                                             (-math.pi / 2, -4.0, False)])
def test_a_light_head_shows_its_lamp_to_its_approach_and_lane_only(rig, flat, yaw, right, lit):
    # A red head 15 m ahead, `right` of the ego. Seen by the ego: yaw 0, its own approach (the -x face); pi, the
    # opposite approach's (its back); pi/2, a road's from the right (its lane side, +y); -pi/2 on the left, a road's
    # from the left (its kerb side and its front).
    ego = EgoState(0.0, 0.0, 0.0, 0.0)
    boxes = scene_boxes([_pole("tl_pole", 15.0, -right, yaw)], ego, {"tl_pole:e": "r"})
    red = _red(rig.render(flat, 0.0, 0.0, 0.0, boxes, CLEAR))
    assert red.any() == lit
    if lit:  # where the pinhole model puts the head: right of centre, wholly above the horizon
        rows, cols = np.nonzero(red)
        cam = rig.cameras[1]
        assert cols.mean() == pytest.approx(cam.col0 + cam.cx + cam.fx * right / (15.0 - CAMERA_X), abs=3)
        assert rows.max() < cam.cy


def test_a_stop_plate_faces_its_approach_in_front_of_its_post_red_on_its_face_only(rig, flat):
    # The post 12 m ahead, 3 m right: the plate's face covers the post at the plate's height (inside the post, the
    # post hid it and only its edges showed).
    ego = EgoState(0.0, 0.0, 0.0, 0.0)
    img = rig.render(flat, 0.0, 0.0, 0.0, scene_boxes([_pole("stop_post", 12.0, -3.0, 0.0)], ego, {}), CLEAR)
    cam = rig.cameras[1]
    ahead = 12.0 - 0.15 - CAMERA_X  # the plate's face, just before the post's
    u = round(cam.col0 + cam.cx + cam.fx * 3.0 / ahead)
    v = round(cam.cy + cam.fy * (CAMERA_Z - 2.0) / ahead)  # 2.0 m up: the plate's middle (1.7 to 2.45 m)
    assert _red(img)[v, u - 1 : u + 2].all()
    rows, cols = np.nonzero(_red(img))
    assert rows.min() < cam.cy < rows.max()  # the plate straddles the horizon (the camera is 2.3 m up)
    assert cols.max() - cols.min() + 1 == pytest.approx(cam.fx * 0.75 / ahead, abs=2)
    behind = rig.render(flat, 0.0, 0.0, 0.0, scene_boxes([_pole("stop_post", 12.0, -3.0, math.pi)], ego, {}), CLEAR)
    assert not _red(behind).any()  # the opposite approach's plate: its grey back
