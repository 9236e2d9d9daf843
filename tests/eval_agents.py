"""Agents for the evaluator's tests, as a lab would write its own (`pd-eval run --agent eval_agents:Name`)."""

import time

from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController
from promptdrive.evaluator.agents import GuardedDriverAgent
from promptdrive.evaluator.rule_agents import RuleAgent


class FullThrottle:
    """Full throttle, no steering, never brakes."""

    def setup(self, plan):
        pass

    def act(self, obs):
        return Control(0.0, 1.0, 0.0)


class StopsForever:
    def setup(self, plan):
        pass

    def act(self, obs):
        return Control(0.0, 0.0, 1.0)


class Raises:
    """Drives for two seconds, then raises."""

    def setup(self, plan):
        pass

    def act(self, obs):
        if obs.time > 2.0:
            raise RuntimeError("the model fell over")
        return Control(0.0, 0.3, 0.0)


class ReturnsNothing:
    """Drives for two seconds, then forgets to return."""

    def setup(self, plan):
        pass

    def act(self, obs):
        return Control(0.0, 0.3, 0.0) if obs.time <= 2.0 else None


class NotANumber:
    """Drives for two seconds, then its steer is NaN (clipping it would steer fully right)."""

    def setup(self, plan):
        pass

    def act(self, obs):
        return Control(0.0 if obs.time <= 2.0 else float("nan"), 0.3, 0.0)


class Exits:
    """Drives for two seconds, then calls sys.exit(0) (which once ended pd-eval with exit 0 and no results)."""

    def setup(self, plan):
        pass

    def act(self, obs):
        if obs.time > 2.0:
            import sys

            sys.exit(0)
        return Control(0.0, 0.3, 0.0)


class Hangs:
    def setup(self, plan):
        pass

    def act(self, obs):
        if obs.time > 1.0:
            time.sleep(3600)
        return Control(0.0, 0.3, 0.0)


class Watcher:
    """Creeps along and records what it was given (the tests look at the last instance)."""

    last = None

    def setup(self, plan):
        self.plan, self.seen = plan, []
        Watcher.last = self

    def act(self, obs):
        self.seen.append(obs)
        return Control(0.0, 0.2 if obs.speed < 2.0 else 0.0, 0.0)


class Rammer:
    """Steers at the target point at up to 7 m/s and never brakes: it runs into what stands in its lane. Gives
    straight-ahead waypoints and its own control, as a driver's output in a DAgger log."""

    def setup(self, plan):
        pass

    def act(self, obs):
        import math

        from promptdrive.collector.agent import AgentOutput

        tx, ty = obs.target_point
        control = Control(max(-1.0, min(1.0, 1.5 * math.atan2(ty, max(tx, 1.0)))), 0.6 if obs.speed < 7.0 else 0.0,
                          0.0)
        step = max(obs.speed, 1.0) * 0.5
        return AgentOutput(control, waypoints=[(step * k, 0.0) for k in range(1, 5)],
                           extra={"own_control": [control.steer, control.throttle, control.brake]})


class NeverBrakes(RuleAgent):
    """The `rule` floor blind to what is ahead: it follows the route at its cruise speed through everything."""

    def obstacle_gap(self, obs, curvature):
        return None


class GuardedBlindPlan(GuardedDriverAgent):
    """driver+guard's safety layer under a plan that brakes for nothing (NeverBrakes's) in place of a model's."""

    def __init__(self):
        self.planner = NeverBrakes()

    def setup(self, plan):
        self.planner.setup(plan)
        self.controller = WaypointController()
        self.setup_guard(plan)

    def predict(self, obs):
        out = self.planner.act(obs)
        return out.waypoints, out.control, 0.0


class InitRaises:
    """Cannot be built (its weights are missing, say)."""

    def __init__(self):
        raise RuntimeError("no weights here")
