"""Waypoints to controls: TransFuser's PID controller (docs/design.md, section 7), in this project's frame (x
forward, y left, steer positive to the left), and the windowed PID it and the expert steer with.

Aim at the mean of the first two waypoints; the desired speed is |w0 − w1| / WAYPOINT_DT; brake when it is under
0.4 m/s or the car is more than 1.1× faster; a turn PID(1.25, 0.75, 0.3) on the aim angle / 90° and a speed
PID(5, 0.5, 1) on the clipped speed error, throttle at most 0.75.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from .definitions import WAYPOINT_DT

TURN_GAINS = (1.25, 0.75, 0.3)  # InterFuser's lateral PID (k_p, k_i, k_d), the expert's too
SPEED_GAINS = (5.0, 0.5, 1.0)  # its speed PID
PID_WINDOW = 40  # errors the integral averages over
BRAKE_SPEED = 0.4  # [m/s] desired speeds under this brake
BRAKE_RATIO = 1.1  # brake when the car is this much faster than desired
CLIP_DELTA = 0.25  # [m/s] speed error the speed PID sees at most
MAX_THROTTLE = 0.75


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
        self.speed = PID(*SPEED_GAINS)

    def control(self, waypoints, speed: float) -> tuple[float, float, float]:
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 2)
        desired = float(np.linalg.norm(wp[0] - wp[1])) / WAYPOINT_DT
        brake = desired < BRAKE_SPEED or speed / max(desired, 1e-6) > BRAKE_RATIO
        aim = wp[:2].mean(axis=0)
        angle = math.degrees(math.atan2(aim[1], max(aim[0], 1e-3))) / 90.0
        steer = float(np.clip(self.turn.step(angle), -1.0, 1.0))
        delta = float(np.clip(desired - speed, 0.0, CLIP_DELTA))
        throttle = 0.0 if brake else float(np.clip(self.speed.step(delta), 0.0, MAX_THROTTLE))
        return steer, throttle, 1.0 if brake else 0.0


def pid_controls(waypoints: np.ndarray, speeds: np.ndarray) -> np.ndarray:
    """The controls the PID makes of each row's waypoints, from a fresh controller (one frame, no history): what
    mining and the corpus's proposals compare a model's own controls with."""
    out = [WaypointController().control(wp, float(v)) for wp, v in zip(waypoints, speeds)]
    return np.array(out, dtype=np.float32).reshape(-1, 3)
