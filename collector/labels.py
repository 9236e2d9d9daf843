"""The waypoint labels (/labels/waypoints): where the ego was later, known only once the route has ended, so they
are taken from the whole logged trajectory when the log is written (docs/design.md section 3). Where someone else
drives (DAgger mining), the labels are where the expert would have driven instead: expert_rollout."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from promptdrive.common.definitions import N_WAYPOINTS, WAYPOINT_DT

from .geometry import world_to_ego
from .logformat import WaypointsFrame



def future_waypoints(trajectory: list[tuple[float, float, float]], tick: int, ticks_apart: int) -> tuple[list, int]:
    """The ego's positions N_WAYPOINTS × `ticks_apart` ticks later, in the ego frame at `tick`; positions past the
    end of the route repeat its last pose. Returns (points, how many are real)."""
    x, y, yaw = trajectory[tick]
    last = len(trajectory) - 1
    idx = [tick + ticks_apart * (k + 1) for k in range(N_WAYPOINTS)]
    valid = sum(j <= last for j in idx)
    pts = np.array([trajectory[min(j, last)][:2] for j in idx])
    return np.round(world_to_ego(pts, x, y, yaw), 3).tolist(), valid


def waypoint_labels(trajectory: list[tuple[float, float, float]], tick: int, dt: float) -> WaypointsFrame:
    """/labels/waypoints of the frame recorded at `tick`. `trajectory`: the ego's (x, y, yaw) at every tick of the
    route and after its last; `dt`: the tick [s]."""
    points, valid = future_waypoints(trajectory, tick, int(round(WAYPOINT_DT / dt)))
    return WaypointsFrame(dt=WAYPOINT_DT, points=points, valid=valid)


def expert_rollout(expert, model, ego, control, actors: list, states: dict) -> WaypointsFrame:
    """/labels/waypoints where the car is not the expert's (DAgger mining): the positions the expert would reach
    from `ego` if it drove from now, having decided `control` this tick. A twin of the expert (Expert.twin) drives
    the bicycle `model` ahead; the other actors move on at constant velocity and the lights stay as they are (the
    world does not react to the rollout). Points after the twin has reached the route's end are not real."""
    dt = model.dt
    twin, ticks = expert.twin(), int(round(WAYPOINT_DT / dt))
    x, y, yaw = ego.x, ego.y, ego.yaw
    end = expert.route.length - 1.0  # [m] within a metre of the goal: arrived
    points, valid = [], 0
    for k in range(1, N_WAYPOINTS * ticks + 1):
        ego = model.step(ego, control)
        if k % ticks == 0:
            points.append((ego.x, ego.y))
            valid += twin.tracker.s < end
        if k < N_WAYPOINTS * ticks:
            moved = [replace(a, x=a.x + a.vx * k * dt, y=a.y + a.vy * k * dt) for a in actors]
            control = twin.act(ego, moved, states).control
    return WaypointsFrame(dt=WAYPOINT_DT, points=np.round(world_to_ego(np.array(points), x, y, yaw), 3).tolist(),
                          valid=valid)
