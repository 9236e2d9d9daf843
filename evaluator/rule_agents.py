"""Closed-loop floors: hand-written agents that read only an Observation, as a learned one does (docs/evaluation.md).

`rule`: pure pursuit towards the observation's target point at a cruise speed (slower where the command turns),
braking for LiDAR returns in the corridor the car is about to sweep. It knows no traffic light.
`rule+lights`: the same, and it stops for a red or yellow lamp that the camera shows on the right of its lane ahead:
the lamp's pixels are found by colour, wholly above the horizon (a head hangs higher than the camera; a stop
sign's plate, a lane marking or a car's light reach below it), and its place in the ego frame follows from the
recorded camera calibration and the head's known height (its top's row, by a pinhole's similar triangles), as a
person reading the image would judge it. `rule+signs`: `rule+lights`, and it stops at a stop sign its camera shows
on its kerb side (a red plate facing it across the horizon: it hangs 1.7 to 2.45 m up, the camera is 2.3 m up;
placed by its bottom's row), stands STOP_SIGN_WAIT, then goes on. All steer along their pursuit arc (its curvature
through the car's wheelbase and steering range) and take throttle and brake from the waypoint controller the
driver uses.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from promptdrive.collector.agent import AgentOutput, Observation, SparsePlan
from promptdrive.collector.sensors.codecs import (
    CameraLayout, LidarSpec, decode_jpeg, decode_ranges, points_from_ranges,
)
from promptdrive.collector.geometry import ego_to_world, point_segment_distance, world_of_gps, world_to_ego
from promptdrive.collector.towns import SIGNAL_CYCLE_S
from promptdrive.collector.vehicle_model import MAX_STEER_ANGLE, WHEELBASE
from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController
from promptdrive.common.definitions import N_WAYPOINTS, STANDING_SPEED, WAYPOINT_DT, Odometer

CRUISE_SPEED = 6.5  # [m/s] the paper's CARLA expert's
LOOKAHEAD_MIN = 6.0  # [m] along the plan, where it aims (pure pursuit's look-ahead)
LOOKAHEAD_TIME = 1.2  # [s] of its speed, where that is farther
TURN_SPEED = 4.0  # [m/s] while the command is a turn
TURN_COMMANDS = ("left", "right")
STOP_GAP = 4.0  # [m] from the front bumper to what it stops for
DECEL = 2.5  # [m/s^2] the speed it may still have at a gap: sqrt(2 · DECEL · (gap − STOP_GAP))
FRONT = 2.4  # [m] the front bumper ahead of the ego's centre
CORRIDOR_HALF_WIDTH = 1.3  # [m] the car's half width and a margin
CORRIDOR_LENGTH = 30.0  # [m] ahead of the front bumper
OBSTACLE_HEIGHTS = (0.3, 2.2)  # [m] above the ground: not the road, not a sign overhead
LAMP_TOP_ABOVE_CAMERA = 1.0  # [m] a light head's top (3.3 m, the renderer's LIGHT_HEAD) above the camera (2.3 m)
LAMP_MIN_PIXELS = 6  # a lamp blob smaller than this is too far to judge
LAMP_RIGHT = (-9.0, 0.5)  # [m] lateral band (ego frame, y left) where the ego's own light stands: its kerb side
LAMP_REACH = 40.0  # [m] ahead, farther lamps are not stopped for yet
# [m] the stop line lies this far past what the camera sees of a pole, a head's lit face or a stop plate (a metre
# past the pole, collector/backends/sumo.py)
LINE_PAST_POLE_FACE = 1.2
# [m] rule+lights stands this far short of a lamp's line: there the head stays in view (nearer, beside the pole,
# 4 in 10 frames lose it)
LAMP_STOP_SHORT = 2.7
# [s] standing held by lamps: a whole signal cycle of the towns. A head shows its lamps to its lane too, so
# another road's red can stay in view; held this long, the lamps are not the car's.
LIGHT_GIVE_UP_S = float(SIGNAL_CYCLE_S)
PLATE_BELOW_CAMERA = 0.6  # [m] a stop plate's bottom (1.7 m, the renderer's STOP_PLATE) below the camera (2.3 m)
PLATE_MIN_PIXELS = 6  # a plate blob smaller than this is too far to judge
PLATE_BLEED_PX = 1.5  # [px] how far the JPEG spreads a plate's red below its edge (on rendered plates, 6-30 m)
PLATE_MIN_ASPECT = 0.35  # width / height: a plate faces its approach (foreshortened beside it); edge-on, 0.1
SIGN_STOP_SHORT = 1.5  # [m] it stands this far short of the line: inside the monitor's 5 m stop zone
SIGN_GONE_M = 10.0  # [m] driven after a stop at a sign before a plate holds it again


class RuleAgent:
    """Target-point pursuit with LiDAR braking (module docstring)."""

    lights = signs = False

    def setup(self, plan: SparsePlan) -> None:
        self.lidar = LidarSpec.from_calibration(plan.calibration["lidar"]) if "lidar" in plan.calibration else None
        camera = plan.calibration.get("camera")
        self.camera = (CameraLayout.from_calibration(camera), camera["cameras"]) if camera and self.lights else None
        self.controller = WaypointController()
        self.targets = np.asarray(plan.targets, dtype=np.float64).reshape(-1, 2)
        self.start: np.ndarray | None = None  # where the car set off (the GPS of its first call)
        # rule+lights: [s] standing held by a lamp; once LIGHT_GIVE_UP_S, lamps are ignored until none is seen
        self.lamp_held, self.lamps_ignored, self.odometer = 0.0, False, Odometer()
        # rule+signs: the distance driven [m] where the plate's line lies (None: none seen), [s] stood at it, the
        # distance driven when that stop was done (None: none done)
        self.sign_at, self.sign_stood, self.sign_done_at = None, 0.0, None
        self._decoded: tuple[bytes | None, np.ndarray | None] = (None, None)  # the last JPEG and its HSV image

    def act(self, obs: Observation) -> AgentOutput:
        tx, ty = self._aim(obs)
        # Pure pursuit: the arc through the ego and the aim point, of curvature 2·y / d².
        curvature = 2.0 * ty / max(tx * tx + ty * ty, 1.0)
        speed = TURN_SPEED if obs.command in TURN_COMMANDS else CRUISE_SPEED
        gaps = [self.obstacle_gap(obs, curvature)]
        if self.camera is not None:
            gaps.append(self._lamp_stop(obs))
            if self.signs:
                gaps.append(self._sign_stop(obs))
        gap = min(g for g in gaps if g is not None) if any(g is not None for g in gaps) else None
        if gap is not None:
            speed = min(speed, speed_at_gap(gap))
        step = speed * WAYPOINT_DT
        waypoints = [_on_arc(step * (k + 1), curvature) for k in range(N_WAYPOINTS)]
        if speed < 0.5:  # hold: zero-length waypoints make the controller brake
            waypoints = [(0.0, 0.0)] * N_WAYPOINTS
        _, throttle, brake = self.controller.control(waypoints, obs.speed)
        # It steers by its own pursuit, the arc's curvature through the bicycle model's geometry: through the
        # controller's aim and PID its arc became a weave across the lane (docs/evaluation.md).
        steer = float(np.clip(math.atan(WHEELBASE * curvature) / MAX_STEER_ANGLE, -1.0, 1.0))
        return AgentOutput(Control(steer, throttle, brake), waypoints=waypoints,
                           extra={"gap_m": None if gap is None else round(gap, 2)})

    def _aim(self, obs: Observation) -> tuple[float, float]:
        """The point LOOKAHEAD ahead along the sparse plan's polyline (the last target passed, the next ones) from
        the car's place on it, in the ego frame, located by GPS and compass; past the goal, straight on along the
        last leg. Chasing the target point itself reaches it at an angle and weaves across the lane from one
        target to the next."""
        if not len(self.targets):
            return obs.target_point
        ego = np.array(world_of_gps(*obs.gps))
        if self.start is None:
            self.start = ego
        target = ego_to_world(np.array([obs.target_point]), ego[0], ego[1], obs.compass)[0]
        k = int(np.argmin(np.linalg.norm(self.targets - target, axis=1)))
        path = world_to_ego(np.vstack([self.start if k == 0 else self.targets[k - 1], self.targets[k:k + 3]]),
                            ego[0], ego[1], obs.compass)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])
        path = path[keep]  # no zero-length legs (the start on a target)
        if len(path) < 2:
            return obs.target_point
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        # The car's place: its projection on the nearest leg (beyond the last one's end where it has passed it).
        dist, t = point_segment_distance(np.zeros(2), path[:-1], path[1:])
        leg = int(np.argmin(dist))
        if leg == len(steps) - 1:
            ab = path[-1] - path[-2]
            t[leg] = max(0.0, float(-path[-2] @ ab) / float(ab @ ab))
        along = float(steps[:leg].sum() + t[leg] * steps[leg]) + max(LOOKAHEAD_MIN, LOOKAHEAD_TIME * obs.speed)
        ends = np.cumsum(steps)
        i = min(int(np.searchsorted(ends, along)), len(steps) - 1)  # past the end: on along the last leg
        share = (along - (ends[i] - steps[i])) / steps[i]
        return tuple(path[i] + share * (path[i + 1] - path[i]))

    def _lamp_stop(self, obs: Observation) -> float | None:
        """The lamp gap rule+lights stops for (LAMP_STOP_SHORT before the line): none for lamps that have held the
        standing car LIGHT_GIVE_UP_S, until the camera shows none."""
        dt = self.odometer.update(obs.time, obs.speed).dt
        line = self.lamp_line(obs)
        if line is None:
            self.lamp_held, self.lamps_ignored = 0.0, False
            return None
        if self.lamps_ignored:
            return None
        self.lamp_held = self.lamp_held + dt if obs.speed < STANDING_SPEED else 0.0
        if self.lamp_held >= LIGHT_GIVE_UP_S - 1e-6:  # (a sum of ticks)
            self.lamps_ignored = True
            return None
        return line - LAMP_STOP_SHORT + STOP_GAP  # speed_at_gap stops STOP_GAP short of a gap

    def _sign_stop(self, obs: Observation) -> float | None:
        """The plate gap rule+signs stops for. A line seen is remembered along the distance driven (beside the
        bumper the plate leaves the camera); once the car has stood STOP_SIGN_WAIT close to it, no plate holds it
        for SIGN_GONE_M of driving (the plate it stopped at is behind it by then)."""
        from promptdrive.collector.expert import STOP_SIGN_WAIT

        odometer = self.odometer.update(obs.time, obs.speed)  # (once per call: _lamp_stop's step is the same)
        driven = odometer.distance
        if self.sign_done_at is not None:
            if driven - self.sign_done_at < SIGN_GONE_M:
                return None
            self.sign_done_at = None
        line = self.sign_line(obs)
        if line is not None:
            self.sign_at = driven + line
        if self.sign_at is None:
            return None
        left = self.sign_at - driven
        standing = obs.speed < STANDING_SPEED
        self.sign_stood = self.sign_stood + odometer.dt if standing and left < 2 * SIGN_STOP_SHORT else 0.0
        if self.sign_stood >= STOP_SIGN_WAIT - 1e-6 or left < -SIGN_STOP_SHORT:  # (a sum of ticks)
            self.sign_done_at, self.sign_at, self.sign_stood = driven, None, 0.0
            return None
        return left - SIGN_STOP_SHORT + STOP_GAP  # speed_at_gap stops STOP_GAP short of a gap

    def obstacle_gap(self, obs: Observation, curvature: float) -> float | None:
        """The gap [m] from the front bumper to the nearest LiDAR return in the corridor along the arc."""
        if self.lidar is None or obs.range_cm is None:
            return None
        p = points_from_ranges(self.lidar, decode_ranges(obs.range_cm))
        low, high = OBSTACLE_HEIGHTS
        ahead = p[(p[:, 0] > FRONT) & (p[:, 0] < FRONT + CORRIDOR_LENGTH) & (p[:, 2] > low) & (p[:, 2] < high)]
        if not len(ahead):
            return None
        offset = ahead[:, 1] - 0.5 * curvature * ahead[:, 0] ** 2  # lateral distance from the arc (small angles)
        inside = ahead[np.abs(offset) < CORRIDOR_HALF_WIDTH]
        return float(inside[:, 0].min() - FRONT) if len(inside) else None

    def _hsv(self, obs: Observation) -> np.ndarray | None:
        """The camera image in HSV, decoded once per observation (the lamp and the plate finders read it)."""
        if obs.camera_jpeg is None:
            return None
        if obs.camera_jpeg is not self._decoded[0]:
            image = decode_jpeg(obs.camera_jpeg, self.camera[0])
            self._decoded = (obs.camera_jpeg, None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2HSV))
        return self._decoded[1]

    def lamp_line(self, obs: Observation) -> float | None:
        """The gap [m] from the front bumper to the stop line of a red or yellow lamp on the ego's kerb side."""
        hsv = self._hsv(obs)
        if hsv is None:
            return None
        cameras = self.camera[1]
        hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        lit = (sat > 150) & (val > 150) & ((hue < 8) | (hue > 172) | ((hue > 15) & (hue < 35)))  # red or amber
        n, _, stats, _ = cv2.connectedComponentsWithStats(lit.astype(np.uint8))
        nearest = None
        for left, top, width, height, area in stats[1:n]:
            u = left + width / 2.0
            view = next(c for c in cameras if c["column_offset"] <= u < c["column_offset"] + c["width"])
            if area < LAMP_MIN_PIXELS or top + height > view["cy"] + 1 or view["cy"] - top < 2:
                continue  # too small, or reaching below the horizon: not a light head
            forward = view["fy"] * LAMP_TOP_ABOVE_CAMERA / (view["cy"] - top)  # along the view's axis
            x, y = _view_to_ego(view, forward, u)
            if LAMP_RIGHT[0] < y < LAMP_RIGHT[1] and FRONT < x < LAMP_REACH:
                line = x + LINE_PAST_POLE_FACE - FRONT
                nearest = line if nearest is None else min(nearest, line)
        return nearest

    def sign_line(self, obs: Observation) -> float | None:
        """The gap [m] from the front bumper to the stop line of a stop sign whose plate the camera shows facing the
        car on its kerb side; None without one."""
        hsv = self._hsv(obs)
        if hsv is None:
            return None
        cameras = self.camera[1]
        hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        red = (sat > 110) & (val > 60) & ((hue < 8) | (hue > 170))  # shaded and graded by the weather
        n, _, stats, _ = cv2.connectedComponentsWithStats(red.astype(np.uint8))
        nearest = None
        for left, top, width, height, area in stats[1:n]:
            u = left + width / 2.0
            view = next(c for c in cameras if c["column_offset"] <= u < c["column_offset"] + c["width"])
            # The plate's lower edge: rows are numbered at pixel centres (as cy is), and the JPEG's halved chroma
            # spreads its red below it.
            bottom = top + height - 0.5 - PLATE_BLEED_PX
            if area < PLATE_MIN_PIXELS or width < PLATE_MIN_ASPECT * height or not top < view["cy"] < bottom - 0.5:
                continue  # too small, seen edge-on, or not across the horizon (a lamp above it, a person below)
            forward = view["fy"] * PLATE_BELOW_CAMERA / (bottom - view["cy"])
            x, y = _view_to_ego(view, forward, u)
            if LAMP_RIGHT[0] < y < LAMP_RIGHT[1] and 0.0 < x < LAMP_REACH:  # (beside the bumper at its line)
                line = x + LINE_PAST_POLE_FACE - FRONT
                nearest = line if nearest is None else min(nearest, line)
        return nearest


class RuleLightsAgent(RuleAgent):
    """`rule` that also stops for the red and yellow lamps its camera shows (module docstring)."""

    lights = True


class RuleSignsAgent(RuleLightsAgent):
    """`rule+lights` that also stops at the stop signs its camera shows (module docstring)."""

    signs = True


def _view_to_ego(view: dict, forward: float, u: float) -> tuple[float, float]:
    """The ego-frame place (x, y) [m] of image column `u` at `forward` [m] along a view's axis (its calibration)."""
    left_m = (view["cx"] - (u - view["column_offset"])) * forward / view["fx"]
    yaw = math.radians(view["yaw_deg"])
    return (view["position"][0] + math.cos(yaw) * forward - math.sin(yaw) * left_m,
            view["position"][1] + math.sin(yaw) * forward + math.cos(yaw) * left_m)


def speed_at_gap(gap: float) -> float:
    """The speed [m/s] the car may still have with `gap` [m] to what it stops for: it stops STOP_GAP before it."""
    return math.sqrt(2.0 * DECEL * max(gap - STOP_GAP, 0.0))


def plan_curvature(waypoints) -> float:
    """The curvature [1/m] of the arc tangent to the ego's heading through a plan's farthest waypoint (2 · y / d²);
    0 for a plan that stands."""
    x, y = max(waypoints, key=lambda p: p[0] * p[0] + p[1] * p[1])
    d2 = x * x + y * y
    return 2.0 * y / d2 if d2 > 1.0 else 0.0


def _on_arc(s: float, curvature: float) -> tuple[float, float]:
    """The point at arc length s [m] along a circle of `curvature` [1/m] tangent to the ego's heading."""
    if abs(curvature) < 1e-6:
        return (s, 0.0)
    angle = s * curvature
    return (math.sin(angle) / curvature, (1.0 - math.cos(angle)) / curvature)
