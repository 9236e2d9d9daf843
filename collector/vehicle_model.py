"""The ego car: a kinematic bicycle model driven by continuous steer / throttle / brake.

Every backend moves the ego with this model, whoever drives it (the expert now, a learned agent later), so the
same controls give the same motion in SUMO and in highway-env.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .world import Control, EgoState

EGO_LENGTH = 4.6  # [m] box length (a mid-size sedan)
EGO_WIDTH = 2.0  # [m]
EGO_HEIGHT = 1.5  # [m]
WHEELBASE = 2.8  # [m]
REAR_TO_CENTRE = 1.4  # [m] rear axle to the box centre (centre of mass at mid-wheelbase)
MAX_STEER_ANGLE = math.radians(60.0)  # [rad] front wheel angle at steer = ±1
MAX_ACCEL = 3.5  # [m/s^2] at full throttle, from rest
MAX_DECEL = 8.0  # [m/s^2] at full brake
ROLLING_DECEL = 0.15  # [m/s^2] coasting resistance
DRAG_COEFF = 0.002  # [1/m] aerodynamic drag: decel = DRAG_COEFF * v^2
MAX_SPEED = 30.0  # [m/s]


@dataclass
class BicycleModel:
    """Integrates the ego state by one tick of `dt` seconds (semi-implicit Euler on the centre of mass)."""

    dt: float = 0.05  # [s]

    def step(self, state: EgoState, control: Control) -> EgoState:
        c = control.clipped()
        v = state.speed
        accel = c.throttle * MAX_ACCEL * (1.0 - v / MAX_SPEED) - c.brake * MAX_DECEL
        accel -= (ROLLING_DECEL + DRAG_COEFF * v * v) if v > 0.0 else 0.0
        v_new = max(0.0, v + accel * self.dt)  # no reversing
        accel = (v_new - v) / self.dt
        delta = c.steer * MAX_STEER_ANGLE
        beta = math.atan(REAR_TO_CENTRE / WHEELBASE * math.tan(delta))  # slip angle at the centre
        v_mid = 0.5 * (v + v_new)
        yaw_rate = v_mid * math.cos(beta) * math.tan(delta) / WHEELBASE
        yaw = state.yaw + yaw_rate * self.dt
        heading = 0.5 * (state.yaw + yaw) + beta
        return EgoState(
            x=state.x + v_mid * math.cos(heading) * self.dt,
            y=state.y + v_mid * math.sin(heading) * self.dt,
            yaw=math.atan2(math.sin(yaw), math.cos(yaw)),
            speed=v_new,
            accel=accel,
            yaw_rate=yaw_rate,
        )
