"""The one interface every simulator backend implements, and the registry that picks one by name.

A backend owns the simulator and the background traffic. It does not move the ego: the runner integrates the
ego's bicycle model and hands the backend the new pose each tick, so any driver drives the same car everywhere.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from promptdrive.common.definitions import TICK_DT

from ..roadmap import RoadMap
from ..routes import Route
from ..towns import TownSpec
from ..world import Actor, EgoState

DENSITIES = ("low", "medium", "high")  # background traffic levels a route can ask for


class Backend(ABC):
    """One simulator in one process. Routes of any of its towns run one after another on the same instance."""

    name: str = ""
    dt: float = TICK_DT  # [s] one tick

    @abstractmethod
    def prepare(self, town: TownSpec) -> None:
        """Build and cache whatever the town needs on disk (called once in the parent before workers start)."""

    @abstractmethod
    def roadmap(self, town: TownSpec) -> RoadMap:
        """The town's static map (cached per process)."""

    @abstractmethod
    def sample_route(self, town: TownSpec, index: int, seed: int, length_m: float) -> Route:
        """A route of about `length_m` metres, a pure function of (town, seed, length_m)."""

    @abstractmethod
    def start_route(self, town: TownSpec, route: Route, seed: int, density: str) -> EgoState:
        """Reset the simulation to a state that depends only on (town, route, seed, density), never on what ran
        before in the process, and place the ego at the route's start."""

    @abstractmethod
    def step(self, ego: EgoState) -> None:
        """Put the ego at `ego` and advance the world by one tick."""

    @abstractmethod
    def actors(self, ego: EgoState, radius: float = 50.0) -> list[Actor]:
        """Every other road user and static prop whose centre is within `radius` metres of the ego, sorted by id."""

    @abstractmethod
    def signal_states(self, route: Route, s: float) -> dict[int, str]:
        """State characters (SUMO's link states: r, y, G, g, s) of the route's signals near arc length `s`."""

    def mirror(self, scripted: list[Actor]) -> None:
        """Put this tick's scripted vehicles (collector.scenarios) into the simulation, moved as the ego is, so that
        the traffic reacts to them; scripted actors missing from the list are taken out. `actors` leaves them out
        (the runner has them already)."""

    def light_states(self, roadmap: RoadMap, ego: EgoState, radius: float = 60.0) -> dict[str, str]:
        """State characters of the traffic-light poles (`roadmap.prop_signals`) near the ego, for the camera."""
        return {}

    @property
    @abstractmethod
    def time(self) -> float:
        """[s] simulation time since the route started."""

    def close(self) -> None:
        """Release the simulator."""


def make_backend(name: str) -> Backend:
    """The backend registered under `name` ("sumo" or "highway"); the simulator is imported only here."""
    if name == "sumo":
        from .sumo import SumoBackend

        return SumoBackend()
    if name == "highway":
        from .highway import HighwayBackend

        return HighwayBackend()
    raise ValueError(f"unknown simulator {name!r}: expected one of sumo, highway")


BACKEND_NAMES = ("sumo", "highway")
