"""The agent interface: what drives the ego in place of the expert (pd-eval), with what a real car has.

An agent is set up with the route's sparse plan (far targets and their commands, GPS-like, as CARLA gives them),
then called at its rate with an Observation: the sensor frame (the logs' rig and calibration), its speed, the last
applied control, the command and the next target point. It returns a Control or an AgentOutput. It never sees the
simulator's privileged state (actors, lights): only the built-in expert does, and it is not an Agent.

Any class with `setup(plan)` and `act(observation)` is an agent (`pd-eval run --agent module:Class`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np

from .logformat import Affordances, ObjectFrame, RouteFrame
from .world import Control


@dataclass(frozen=True)
class SparsePlan:
    """The route as a GPS-like sparse plan: far target points (world frame [m] and latitude/longitude [deg]) with
    the command that leads to each (routes.COMMAND_NAMES), and the sensors' calibration."""

    targets: list[tuple[float, float]]
    gps: list[tuple[float, float]]
    commands: list[str]
    calibration: dict
    route_length: float  # [m]


@dataclass
class Observation:
    time: float  # [s] since the route started
    speed: float  # [m/s]
    last_control: Control  # applied at the previous tick
    command: str  # the current high-level command (routes.COMMAND_NAMES)
    target_point: tuple[float, float]  # [m] the next far target in the ego frame (x forward, y left)
    gps: tuple[float, float]  # [deg] latitude, longitude
    compass: float  # [rad] the ego's heading in the world frame
    camera_jpeg: bytes | None = None  # the front camera, 160×704 JPEG, as in the logs
    range_cm: np.ndarray | None = None  # (32, 720) uint16 LiDAR range image [cm], as in the logs


@dataclass
class AgentOutput:
    """A control and whatever the agent wants logged beside it."""

    control: Control
    waypoints: list[tuple[float, float]] | None = None  # [m] ego frame, if the agent predicts them
    text: str | None = None  # an LM's answer
    uncertainty: float | None = None
    requeries: int = 0  # LM re-queries made for this call
    parse_failed: bool = False  # the answer did not parse (the agent fell back to braking)
    uncertainty_triggered: bool = False  # driver+lm: the driver's uncertainty passed the threshold, the LM was asked
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Perception:
    """The perception ground truth of the current tick, exactly as a log's frame records it (/perception/objects,
    /route/plan, /perception/affordances): what an object-level planner is trained on and driven with."""

    objects: list[ObjectFrame]
    plan: RouteFrame
    affordances: Affordances


class PrivilegedView:
    """What only a privileged diagnostic agent (run_route's agent_privileged, which pd-eval sets for the kinds it
    marks privileged: evaluator/ceilings.py) is given besides the Observation: the expert's plan from the current
    state and the perception ground truth. No agent scored as a driver sees it. Each part is made when first read
    (the plan drives a twin of the expert 2 s ahead)."""

    def __init__(self, control: Control, plan: Callable[[], list[tuple[float, float]]],
                 perception: Callable[[], Perception]):
        self.control = control  # the expert's control at this tick
        self._plan, self._perception = plan, perception

    @cached_property
    def waypoints(self) -> list[tuple[float, float]]:
        """[m] ego frame, the expert's rollout at 0.5 s steps."""
        return self._plan()

    @cached_property
    def perception(self) -> Perception:
        return self._perception()


@runtime_checkable
class Agent(Protocol):
    def setup(self, plan: SparsePlan) -> None: ...

    def act(self, observation: Observation) -> Control | AgentOutput: ...


def as_output(result: Control | AgentOutput) -> AgentOutput:
    """An agent's answer as an AgentOutput (a bare Control is one without extras)."""
    if isinstance(result, AgentOutput):
        return result
    if isinstance(result, Control):
        return AgentOutput(result)
    raise TypeError(f"an agent returns a Control or an AgentOutput, not {type(result).__name__}")
