"""The collection config: one typed record per run, validated on creation, hashed into every log."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from .backends.base import BACKEND_NAMES, DENSITIES
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.definitions import TICK_HZ
from promptdrive.common.hashing import json_digest
from .expert import EXPERT_PRESETS
from .scenarios import scenario_rates
from .sensors.rig import SENSOR_CHOICES
from .sensors.weather import PRESETS
from .towns import TOWNS, towns_of

ROUTE_LENGTH_SPREAD = 0.25  # each route's length is drawn within ±25 % of the requested mean
MIN_ROUTE_LENGTH = 50.0  # [m] shorter routes cannot be planned (a route needs a start, a goal and room to stop)
MAX_PERTURB = 0.5  # a car perturbed more than half the time shows more drift than driving
MAX_START_OFFSET = 1.5  # [m] a 1.9 m car this far off a 3.2 m lane's centre has a wheel over its line
_LATER_OPTIONS = {"perturb": 0.0, "start_offset": 0.0}  # option -> default


class ConfigError(PromptDriveError):
    """Bad user input; the message names the flag or file and what was expected."""


@dataclass
class CollectConfig:
    # Number of routes, spread over the towns in turn.
    routes: int = 4
    # Simulator backend: "sumo" (urban towns) or "highway" (highway-env scenarios).
    simulator: str = "sumo"
    # Town ids to use; empty means every town of the simulator.
    towns: list[str] = field(default_factory=list)
    # Seed of the whole run; route k gets a seed derived from (seed, k).
    seed: int = 0
    # Mean route length [m] (the paper's routes are about 400 m).
    route_length: float = 400.0
    # Frames recorded per second of simulation (must divide the 20 Hz tick rate).
    record_hz: float = 2.0
    # Background traffic: low, medium, high, or mixed (drawn per route from its seed).
    density: str = "mixed"
    # Sensors rendered into the logs: none, camera, lidar or all.
    sensors: str = "all"
    # Also log the LiDAR as a Foxglove point cloud (bigger logs; for watching a route in Foxglove).
    viewable: bool = False
    # How the expert drives: careful (up to a share of the limit, curvature-limited turns) or paper (6.5 m/s).
    expert: str = "careful"
    # Scenario events (collector.scenarios): none, default, or kind=rate pairs in events per km (after default, they
    # change the default rates), e.g. "default,cut_in=2".
    scenarios: str = "default"
    # Recovery data (collector.perturbation, DART): the share of each route's time the executed control is perturbed
    # in seeded episodes (0: none); labels stay the expert's.
    perturb: float = 0.0
    # [m] each route starts up to this far to the side of its lane centre, drawn per route (0: on the centre).
    start_offset: float = 0.0

    def __post_init__(self) -> None:
        if self.routes <= 0:
            raise ConfigError(f"--routes must be a positive number of routes, got {self.routes}")
        if self.simulator not in BACKEND_NAMES:
            raise ConfigError(f"--sim {self.simulator!r} is unknown: expected one of {', '.join(BACKEND_NAMES)}")
        available = towns_of(self.simulator)
        if not self.towns:
            self.towns = available
        for town in self.towns:
            if town not in TOWNS:
                raise ConfigError(f"--towns: unknown town {town!r}; towns of --sim {self.simulator}: "
                                  f"{', '.join(available)}")
            if town not in available:
                raise ConfigError(f"--towns: {town!r} is a {TOWNS[town].backend} town, not a {self.simulator} one; "
                                  f"use --sim {TOWNS[town].backend} or one of: {', '.join(available)}")
        if not self.route_length >= MIN_ROUTE_LENGTH or self.route_length != self.route_length:
            raise ConfigError(f"--route-length must be at least {MIN_ROUTE_LENGTH:.0f} m, got {self.route_length}")
        if self.seed < 0:
            raise ConfigError(f"--seed must be a non-negative integer, got {self.seed}")
        ratio = TICK_HZ / self.record_hz if self.record_hz > 0 else 0
        if not (0 < self.record_hz <= TICK_HZ and abs(ratio - round(ratio)) < 1e-9):
            raise ConfigError(f"--record-hz must divide the {TICK_HZ} Hz tick rate (e.g. 1, 2, 4, 5, 10, 20), "
                              f"got {self.record_hz}")
        if self.sensors not in SENSOR_CHOICES:
            raise ConfigError(f"--sensors {self.sensors!r} is unknown: expected one of {', '.join(SENSOR_CHOICES)}")
        if self.viewable and self.sensors not in ("lidar", "all"):
            raise ConfigError("--viewable adds the LiDAR point cloud: it needs --sensors lidar or all")
        if self.expert not in EXPERT_PRESETS:
            raise ConfigError(f"--expert {self.expert!r} is unknown: expected one of {', '.join(EXPERT_PRESETS)}")
        try:
            scenario_rates(self.scenarios)
        except ValueError as e:
            raise ConfigError(f"--scenarios: {e}") from None
        if not 0.0 <= self.perturb <= MAX_PERTURB:
            raise ConfigError(f"--perturb must be a share of the route's time in [0, {MAX_PERTURB}], got "
                              f"{self.perturb}")
        if not 0.0 <= self.start_offset <= MAX_START_OFFSET:
            raise ConfigError(f"--start-offset must be in [0, {MAX_START_OFFSET}] m, got {self.start_offset}")
        if self.density not in (*DENSITIES, "mixed"):
            raise ConfigError(f"--density {self.density!r} is unknown: expected one of {', '.join(DENSITIES)}, mixed")

    @property
    def ticks_per_frame(self) -> int:
        return int(round(TICK_HZ / self.record_hz))

    def to_dict(self) -> dict:
        # Options added after a release are left out at their default: older runs keep their config and its hash.
        return {k: v for k, v in asdict(self).items() if not (k in _LATER_OPTIONS and v == _LATER_OPTIONS[k])}

    @property
    def digest(self) -> str:
        return json_digest(self.to_dict())


@dataclass(frozen=True)
class RouteSpec:
    """Everything that decides one route; a pure function of the config and the route's index."""

    index: int
    simulator: str
    town: str
    seed: int
    length_m: float
    density: str
    weather: str

    @property
    def name(self) -> str:
        return f"route-{self.index:05d}"


def plan_routes(config: CollectConfig) -> list[RouteSpec]:
    specs = []
    for k in range(config.routes):
        seed = int(np.random.SeedSequence([config.seed, k]).generate_state(1)[0] & 0x7FFFFFFF)
        rng = np.random.default_rng(seed)
        length = config.route_length * float(rng.uniform(1 - ROUTE_LENGTH_SPREAD, 1 + ROUTE_LENGTH_SPREAD))
        density = config.density if config.density != "mixed" else DENSITIES[int(rng.integers(len(DENSITIES)))]
        weather = tuple(PRESETS)[int(rng.integers(len(PRESETS)))]
        town = config.towns[k % len(config.towns)]
        specs.append(RouteSpec(k, config.simulator, town, seed, round(length, 1), density, weather))
    return specs
