"""Privileged diagnostics (docs/evaluation.md, "Where the loop breaks"): agents that are given what no driver sees,
to tell a perception or data problem from a control one. They are marked privileged wherever they are scored.

`expert-waypoints`: the controller's ceiling. At each call, the expert's own plan from the state the car is in (its
rollout: the waypoints it would drive through, 0.5 s apart) goes through the same waypoint controller the driver's
waypoints go through. A driver whose waypoints were the expert's would score this: what it loses against the
expert is the controller's; what a driver loses against it is its waypoints'.
"""

from __future__ import annotations

from promptdrive.collector.agent import AgentOutput, Observation, PrivilegedView, SparsePlan
from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController


class ExpertWaypointsAgent:
    """Given the PrivilegedView only when pd-eval runs it as `--agent expert-waypoints` (agents.KINDS)."""

    def setup(self, plan: SparsePlan) -> None:
        self.controller = WaypointController()

    def act(self, obs: Observation, view: PrivilegedView) -> AgentOutput:
        return AgentOutput(Control(*self.controller.control(view.waypoints, obs.speed)), waypoints=view.waypoints)
