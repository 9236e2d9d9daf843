"""The ego car: a kinematic bicycle model driven by continuous steer / throttle / brake, with a friction circle.

Every backend moves the ego with this model, whoever drives it (the expert or a learned agent), so the same
controls give the same motion in SUMO and in highway-env. The tyres hold at most mu·g of combined longitudinal and
lateral acceleration (the friction circle, mu from the road surface of the weather): pedal accelerations beyond it
are cut to it, and a turn that asks for more lateral acceleration than is left under-steers: the yaw rate is cut
to what the grip allows, so a car too fast for a bend runs wide and leaves its lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from promptdrive.common.definitions import TICK_DT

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
GRAVITY = 9.81  # [m/s^2]
MU_DRY = 0.9  # tyre-road friction coefficient, dry asphalt
# Friction by road surface; the weather presets name their surface (sensors.weather).
ROAD_FRICTION = {"dry": MU_DRY, "wet": 0.6, "rain": 0.5}


@dataclass
class BicycleModel:
    """Integrates the ego state by one tick of `dt` seconds (semi-implicit Euler on the centre of mass), within
    the friction circle of radius mu·g."""

    dt: float = TICK_DT  # [s]
    mu: float = MU_DRY  # tyre-road friction coefficient

    def step(self, state: EgoState, control: Control) -> EgoState:
        c = control.clipped()
        v = state.speed
        grip = self.mu * GRAVITY  # [m/s^2] radius of the friction circle
        tyre = c.throttle * MAX_ACCEL * (1.0 - v / MAX_SPEED) - c.brake * MAX_DECEL
        tyre = max(-grip, min(grip, tyre))  # wheelspin or locked wheels beyond the grip
        accel = tyre - ((ROLLING_DECEL + DRAG_COEFF * v * v) if v > 0.0 else 0.0)
        v_new = max(0.0, v + accel * self.dt)  # no reversing
        accel = (v_new - v) / self.dt
        delta = c.steer * MAX_STEER_ANGLE
        beta = math.atan(REAR_TO_CENTRE / WHEELBASE * math.tan(delta))  # slip angle at the centre
        v_mid = 0.5 * (v + v_new)
        yaw_rate = v_mid * math.cos(beta) * math.tan(delta) / WHEELBASE
        # The lateral acceleration the turn asks for, against what the circle leaves after the pedals' share.
        lateral = v_mid * yaw_rate
        available = math.sqrt(max(0.0, grip * grip - tyre * tyre))
        skidding = abs(lateral) > available
        if skidding:  # under-steer: the tyres give only `available`; the car runs wide
            scale = available / abs(lateral)
            yaw_rate *= scale
            beta *= scale
        yaw = state.yaw + yaw_rate * self.dt
        heading = 0.5 * (state.yaw + yaw) + beta
        return EgoState(
            x=state.x + v_mid * math.cos(heading) * self.dt,
            y=state.y + v_mid * math.sin(heading) * self.dt,
            yaw=math.atan2(math.sin(yaw), math.cos(yaw)),
            speed=v_new,
            accel=accel,
            yaw_rate=yaw_rate,
            skidding=skidding,
        )

    def parameters(self) -> dict:
        """The vehicle model's parameters, with units in the names (the route metadata records them)."""
        return {"length_m": EGO_LENGTH, "width_m": EGO_WIDTH, "height_m": EGO_HEIGHT, "wheelbase_m": WHEELBASE,
                "rear_to_centre_m": REAR_TO_CENTRE, "max_steer_angle_rad": round(MAX_STEER_ANGLE, 6),
                "max_accel_mps2": MAX_ACCEL, "max_decel_mps2": MAX_DECEL, "rolling_decel_mps2": ROLLING_DECEL,
                "drag_coeff_per_m": DRAG_COEFF, "max_speed_mps": MAX_SPEED, "mu": self.mu, "gravity_mps2": GRAVITY}
