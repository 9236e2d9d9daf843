"""The quantities two stages must agree on, defined once (docs/design.md section 2): the clock, the waypoint
horizon, what "standing" and "stopped" mean, traffic-light states, route commands, infraction kinds with the CARLA
leaderboard's names, sample ids, and the disagreement between a model's controls and its waypoints'."""

from __future__ import annotations

from dataclasses import dataclass

# The clock: the simulation, the expert and every agent tick at 20 Hz.
TICK_HZ = 20
TICK_DT = 1.0 / TICK_HZ  # [s]

# The waypoint horizon: 4 future ego positions 0.5 s apart (TransFuser's). Recorded in every log's waypoint labels
# and in a corpus's info.json; later stages read it from there.
N_WAYPOINTS = 4
WAYPOINT_DT = 0.5  # [s]
HORIZONS = tuple(WAYPOINT_DT * (k + 1) for k in range(N_WAYPOINTS))  # [s] 0.5, 1.0, 1.5, 2.0

# Two speeds, two meanings.
STANDING_SPEED = 0.1  # [m/s] standing still: the leaderboard's blocked rule and collisions not at fault, and waits
STOPPED_SPEED = 0.3  # [m/s] "stopped" as the driving language says it (an object or the ego) and the stop metrics

# Traffic lights: the colours every stage speaks, and SUMO's link-state letters ('u' is red-yellow: no entry).
LIGHT_STATES = ("red", "yellow", "green")
SUMO_LIGHT_COLOUR = {"r": "red", "R": "red", "u": "red", "y": "yellow", "Y": "yellow", "g": "green", "G": "green"}


def light_colour(sumo_state: str) -> str | None:
    """The colour of a SUMO link state letter, None for one that shows none (off, blinking, unknown)."""
    return SUMO_LIGHT_COLOUR.get(sumo_state)


# What bounds the expert's target speed (its decision's `cause`, the facts' `cause`): shared by the collector, the
# descriptor and the trainer's auxiliary labels.
CAUSES = ("lane", "turn_left", "turn_right", "red_light", "yellow_light", "stop_sign", "follow", "yield", "goal",
          "overtake")

# Route commands: CARLA's RoadOption values.
COMMANDS = {
    "void": -1,
    "left": 1,
    "right": 2,
    "straight": 3,
    "follow_lane": 4,
    "change_lane_left": 5,
    "change_lane_right": 6,
}
COMMAND_NAMES = {v: k for k, v in COMMANDS.items()}


@dataclass(frozen=True)
class InfractionKind:
    name: str  # as the infraction monitor logs it
    leaderboard: str  # the CARLA leaderboard's key (statistics_manager.py)
    penalty: float | None  # the infraction score's factor; None: none (outside lanes scales by share, terminal ones)
    label: str  # a few words for tables and plots
    terminal: bool = False  # ends the route as failed (RC freezes)
    fault: bool = True  # caused by a driver's action within seconds (a timeout or being blocked is no one frame's)


INFRACTIONS = {k.name: k for k in (
    InfractionKind("collision_pedestrian", "collisions_pedestrian", 0.50, label="pedestrian"),
    InfractionKind("collision_vehicle", "collisions_vehicle", 0.60, label="vehicle"),
    InfractionKind("collision_static", "collisions_layout", 0.65, label="static"),
    InfractionKind("red_light", "red_light", 0.70, label="red light"),
    InfractionKind("stop_sign", "stop_infraction", 0.80, label="stop sign"),
    InfractionKind("outside_route_lanes", "outside_route_lanes", None, label="off-road"),
    InfractionKind("route_deviation", "route_dev", None, terminal=True, label="deviation"),
    InfractionKind("blocked", "vehicle_blocked", None, terminal=True, fault=False, label="blocked"),
    InfractionKind("timeout", "route_timeout", None, terminal=True, fault=False, label="timeout"),
)}
INFRACTION_KINDS = tuple(INFRACTIONS)
FAULTS = frozenset(k.name for k in INFRACTIONS.values() if k.fault)
LEADERBOARD_NAMES = {k.name: k.leaderboard for k in INFRACTIONS.values()}


class StandingClock:
    """Seconds the car has stood still (under STANDING_SPEED, as the expert's stop-sign wait counts) up to now, 0
    while it moves: what a car knows of its own recent past. The corpus's `stood_s` column and a driver's input in
    closed loop come from the same clock."""

    def __init__(self) -> None:
        self.since: float | None = None

    def update(self, time: float, speed: float) -> float:
        if speed >= STANDING_SPEED:
            self.since = None
            return 0.0
        if self.since is None:
            self.since = time
        return time - self.since


@dataclass
class Odometer:
    """The distance driven along a route and the last call's time step, stepped once per agent call: every reader
    of the same call (a driver's stop-sign memory, driver+guard's lines, rule+lights' lamps) gets the same step."""

    time: float | None = None  # [s] of the last call
    dt: float = 0.0  # [s] from the call before it
    distance: float = 0.0  # [m]

    def update(self, time: float, speed: float) -> Odometer:
        if time != self.time:
            self.dt = 0.0 if self.time is None else max(time - self.time, 0.0)
            self.time = time
            self.distance += speed * self.dt
        return self


def sample_id(run: str, route: int, index: int) -> str:
    """A frame's id in every corpus and mined table: run / route / frame index."""
    return f"{run}/{route:05d}/{index:05d}"


def live_sample_id(time: float) -> str:
    """The id of what a car sees while it drives (pd-eval): it picks the template phrasings as a row's id does."""
    return f"eval/{time:.2f}"


# A model's own controls against the controls the waypoint controller makes of its waypoints: the corpus's
# re-query prompt states this sum, and the lm agent re-queries when it exceeds REQUERY_DISAGREEMENT.
REQUERY_DISAGREEMENT = 0.3  # Σ|own − PID| over steer, throttle, brake


def disagreement(own, pid):
    """Σ |own − pid| over (steer, throttle, brake): a float for one pair, an array for (N, 3) arrays (of their dtype,
    as pd-mine's float32 columns)."""
    import numpy as np

    d = np.abs(np.asarray(own) - np.asarray(pid)).sum(axis=-1)
    return float(d) if d.ndim == 0 else d
