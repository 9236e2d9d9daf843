"""Waypoints to controls, in this project's frame (x forward, y left, steer positive to the left), and the windowed
PID that it and the expert steer with (docs/design.md, section 7).

TransFuser's PID controller aims at the mean of the first two waypoints and brakes fully whenever the car is 1.1×
faster than |w0 − w1| / WAYPOINT_DT. Driving the expert's own plan through it scored DS 84 on `long` against the
expert's 93 (docs/evaluation.md): at walking pace its aim point collapses onto the car, so turns out of a stop
start late, and its all-or-nothing brake makes creeping behind a queue a series of lurches. This one reads the
plan the way the expert reads its route:

- lateral: the aim point lies AIM_DISTANCE_MIN + AIM_TIME × speed along the polyline car → w0 → … → w3 (extended
  along its last segment when the plan is shorter), the turn PID(1.25, 0.75, 0.3) on its angle / 90°;
- longitudinal: the desired speed is still |w0 − w1| / WAYPOINT_DT. The throttle (at most 0.75) and, above
  BRAKE_RATIO × desired, the brake ask for the acceleration that reaches it in BRAKE_HORIZON; where the plan stops
  (desired under BRAKE_SPEED) the brake asks for the deceleration that stops within the plan's length, and holds
  fully once the car is all but standing (a learned plan's noise at a stop must not creep it past a stop line).
  The car's pedal figures are vehicle_model's (a test ties them).
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .definitions import STOPPED_SPEED, WAYPOINT_DT

TURN_GAINS = (1.25, 0.75, 0.3)  # InterFuser's lateral PID (k_p, k_i, k_d), the expert's too
SPEED_GAINS = (5.0, 0.5, 1.0)  # the expert's speed PID (TransFuser's)
PID_WINDOW = 40  # errors the integral averages over
BRAKE_SPEED = 0.4  # [m/s] desired speeds under this brake
BRAKE_RATIO = 1.1  # brake when the car is this much faster than desired
CLIP_DELTA = 0.25  # [m/s] speed error the expert's speed PID sees at most
MAX_THROTTLE = 0.75
# [m/s] below it a driver with a target-speed head drives the head's speed along its waypoints' path, not the
# waypoints' own (trainer.driver.driven_plan): waypoints that read the speed keep the car's, so a car pulling
# away at 0.5 m/s crept on at 0.5 m/s where the head said 3 (docs/evaluation.md, tenth step). At every speed.
HEAD_DECIDES_BELOW = math.inf
AIM_DISTANCE_MIN = 2.0  # [m] look-ahead of the aim point at rest (the expert's too)
AIM_TIME = 0.3  # [s] the look-ahead grows with speed
STEER_ANGLE_SCALE = 90.0  # [deg] the aim angle that steers fully
MIN_PLAN_LENGTH = 0.3  # [m] a plan shorter than this has no direction: steer straight
MIN_RETIMED_PATH = 1.0  # [m] a path shorter than this is not re-timed along (plan_at_speed: the target's direction)
BRAKE_HORIZON = 0.75  # [s] the brake reaches the desired speed in this (the time of |w0 − w1|'s midpoint)
FULL_BRAKE_DECEL = 8.0  # [m/s^2] the car's deceleration at full brake (collector/vehicle_model.MAX_DECEL; tested)
FULL_THROTTLE_ACCEL = 3.5  # [m/s^2] its acceleration from rest at full throttle (vehicle_model.MAX_ACCEL; tested)
COAST_DECEL = 0.15  # [m/s^2] its rolling resistance (vehicle_model.ROLLING_DECEL; tested)
MIN_STOP_DISTANCE = 0.1  # [m] a stop planned closer than this is planned over this (no division by zero)
MIN_BRAKE = 0.05  # a brake the controller asks for is at least this (braking is never a zero pedal)


class PID:
    """PID over a window of the last n errors (InterFuser's PIDController)."""

    def __init__(self, k_p: float, k_i: float, k_d: float, n: int = PID_WINDOW):
        self.k_p, self.k_i, self.k_d = k_p, k_i, k_d
        self.window: deque[float] = deque([0.0] * n, maxlen=n)

    def step(self, error: float) -> float:
        self.window.append(error)
        integral = sum(self.window) / len(self.window)
        derivative = self.window[-1] - self.window[-2]
        return self.k_p * error + self.k_i * integral + self.k_d * derivative


class WaypointController:
    """Stateful (the PIDs' windows): one per driven route. `control` gives (steer, throttle, brake)."""

    def __init__(self) -> None:
        self.turn = PID(*TURN_GAINS)

    def control(self, waypoints, speed: float) -> tuple[float, float, float]:
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        path = np.vstack([np.zeros((1, 2)), wp])
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        steer = float(np.clip(self.turn.step(_aim_angle(path, steps, speed)), -1.0, 1.0))
        desired = float(steps[1]) / WAYPOINT_DT
        brake = _brake(speed, desired, float(steps.sum()))
        return steer, 0.0 if brake > 0.0 else _throttle(speed, desired), brake


def aim_point(path: np.ndarray, steps: np.ndarray, distance: float) -> np.ndarray | None:
    """The point `distance` along the polyline `path` (its segment lengths `steps`), extended along its last
    segment of some length; None where the whole polyline is too short to have a direction."""
    total = float(steps.sum())
    if total < MIN_PLAN_LENGTH:
        return None
    ends = np.cumsum(steps)
    k = int(np.searchsorted(ends, distance))
    if k >= len(steps):  # beyond the plan: along its last segment that has a length and leads forward
        k = int(np.flatnonzero(steps > 1e-6)[-1])
        if path[k + 1][0] < path[k][0]:  # a learned plan that ends going back: along the chord to its far end
            far = path[int(np.argmax(np.linalg.norm(path, axis=1)))]
            return far * (distance / max(float(np.linalg.norm(far)), 1e-6))
    start = ends[k] - steps[k]
    share = (distance - start) / max(float(steps[k]), 1e-6)
    return path[k] + share * (path[k + 1] - path[k])


def capped_plan(waypoints, speed: float) -> list[tuple[float, float]]:
    """The plan along the same path no faster than `speed` [m/s]: waypoint k at most (k + 1) · speed · WAYPOINT_DT
    along the polyline car → w0 → … (where the plan is slower, unchanged); a hold (every waypoint on the car)
    under BRAKE_SPEED. What a safety layer does to a learned plan: it slows it, it never steers it."""
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if speed < BRAKE_SPEED:
        return [(0.0, 0.0)] * len(wp)
    path = np.vstack([np.zeros((1, 2)), wp])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    along = np.cumsum(steps)
    out = []
    for k, s in enumerate(along):
        reach = min(float(s), (k + 1) * speed * WAYPOINT_DT)
        j = min(int(np.searchsorted(along, reach)), len(steps) - 1)
        share = (reach - (along[j] - steps[j])) / max(float(steps[j]), 1e-9)
        out.append(tuple(map(float, path[j] + share * (path[j + 1] - path[j]))))
    return out


def plan_at_speed(waypoints, speed: float, direction) -> list[tuple[float, float]]:
    """The plan along the same path at `speed` [m/s]: waypoint k (k + 1) · speed · WAYPOINT_DT along the polyline
    car → w0 → … (extended along its last segment), so that the controller drives the path at that speed; where the
    path is shorter than MIN_RETIMED_PATH (a plan at a standstill has no direction to speak of), along `direction`
    (a unit vector, ego frame); a hold (every waypoint on the car) under BRAKE_SPEED. How a driver that predicts its
    speed apart from its path (a target-speed head) is driven."""
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
    if speed < BRAKE_SPEED:
        return [(0.0, 0.0)] * len(wp)
    path = np.vstack([np.zeros((1, 2)), wp])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    heading = np.asarray(direction, dtype=np.float64)
    out = []
    for k in range(len(wp)):
        reach = (k + 1) * speed * WAYPOINT_DT
        point = aim_point(path, steps, reach) if steps.sum() >= MIN_RETIMED_PATH else None
        out.append(tuple(map(float, point if point is not None else reach * heading)))
    return out


def aim_angle(aim) -> float:
    """The turn PID's error: the angle to an aim point in the ego frame, as a share of STEER_ANGLE_SCALE."""
    return math.degrees(math.atan2(aim[1], max(aim[0], 1e-3))) / STEER_ANGLE_SCALE


def _aim_angle(path: np.ndarray, steps: np.ndarray, speed: float) -> float:
    aim = aim_point(path, steps, AIM_DISTANCE_MIN + AIM_TIME * speed)
    if aim is None or aim[0] <= 0.0:  # no direction, or one behind the car (which would steer fully): straight
        return 0.0
    return aim_angle(aim)


def _throttle(speed: float, desired: float) -> float:
    """The throttle that reaches the desired speed in BRAKE_HORIZON, against the coasting resistance."""
    accel = (desired - speed) / BRAKE_HORIZON + COAST_DECEL
    return float(np.clip(accel / FULL_THROTTLE_ACCEL, 0.0, MAX_THROTTLE))


def _brake(speed: float, desired: float, plan_length: float) -> float:
    """0 (drive), or the brake the plan asks for: its stop within its length (held once the car all but stands),
    or its slower speed in BRAKE_HORIZON."""
    if desired < BRAKE_SPEED:
        return 1.0 if speed < STOPPED_SPEED else _stopping_brake(speed, plan_length)
    if speed > BRAKE_RATIO * desired:
        return float(np.clip((speed - desired) / BRAKE_HORIZON / FULL_BRAKE_DECEL, MIN_BRAKE, 1.0))
    return 0.0


def _stopping_brake(speed: float, distance: float) -> float:
    decel = speed * speed / (2.0 * max(distance, MIN_STOP_DISTANCE))
    return float(np.clip(decel / FULL_BRAKE_DECEL, MIN_BRAKE, 1.0))


def pid_controls(waypoints: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """The controls the PID makes of each row's waypoints, from a fresh controller (one frame, no history): what
    mining and the corpus's proposals compare a model's own controls with."""
    out = [WaypointController().control(wp, float(v)) for wp, v in zip(waypoints, speeds)]
    return np.array(out, dtype=np.float32).reshape(-1, 3)
