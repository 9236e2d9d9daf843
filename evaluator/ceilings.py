"""Privileged diagnostics (docs/evaluation.md, "Where the loop breaks"): agents that are given what no driver sees,
to tell a perception or data problem from a control one. They are marked privileged wherever they are scored.

`expert-waypoints`: the controller's ceiling. At each call, the expert's own plan from the state the car is in (its
rollout: the waypoints it would drive through, 0.5 s apart) goes through the same waypoint controller the driver's
waypoints go through. A driver whose waypoints were the expert's would score this: what it loses against the
expert is the controller's; what a driver loses against it is its waypoints'.

`planner`: the learning ceiling. The object-level planner (trainer/planner.py), trained on the corpus's logged
objects, lights and route, given this tick's perception ground truth as a log's frame would record it; its
waypoints go through the same controller. A sensor driver that fails where it drives has a perception problem.
"""

from __future__ import annotations

from promptdrive.collector.agent import AgentOutput, Observation, PrivilegedView, SparsePlan
from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController


class PlannerAgent:
    """Given the PrivilegedView only when pd-eval runs it as `--agent planner --ckpt FOLDER` (agents.KINDS)."""

    def __init__(self, ckpt: str, device: str = "cpu"):
        from promptdrive.trainer.planner import load_planner

        self.model, self.record = load_planner(ckpt)
        self.checkpoint = ckpt

    def setup(self, plan: SparsePlan) -> None:
        self.controller = WaypointController()

    def act(self, obs: Observation, view: PrivilegedView) -> AgentOutput:
        from promptdrive.trainer.planner import plan_waypoints

        waypoints = plan_waypoints(self.model, obs.speed, view.perception)
        return AgentOutput(Control(*self.controller.control(waypoints, obs.speed)), waypoints=waypoints)


class ExpertWaypointsAgent:
    """Given the PrivilegedView only when pd-eval runs it as `--agent expert-waypoints` (agents.KINDS)."""

    def setup(self, plan: SparsePlan) -> None:
        self.controller = WaypointController()

    def act(self, obs: Observation, view: PrivilegedView) -> AgentOutput:
        return AgentOutput(Control(*self.controller.control(view.waypoints, obs.speed)), waypoints=view.waypoints)
