"""The agents pd-eval can run: `expert` (the collector's privileged expert), `driver` (a pd-train driver checkpoint,
its waypoints turned into controls by the waypoint controller), `lm` (a pd-train lm checkpoint that answers the corpus's
prompt; evaluator/lm_agent.py), and any class `module:Class` with setup(plan) and act(observation)
(promptdrive.collector.agent)."""

from __future__ import annotations

import importlib
import math
from pathlib import Path
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from promptdrive.collector.agent import Agent, AgentOutput, Observation, SparsePlan
from promptdrive.collector.world import Control
from promptdrive.common.controller import HEAD_DECIDES_BELOW, WaypointController
from promptdrive.common.definitions import Odometer, StandingClock, live_sample_id
from promptdrive.common.errors import PromptDriveError

class AgentProblem(PromptDriveError, ValueError):
    """An --agent that cannot be made: names it and what was expected."""


@dataclass(frozen=True)
class AgentSpec:
    """What pd-eval was asked to run; recorded in the results, and used to resume."""

    # a KINDS name (expert, rule, rule+lights, rule+signs, expert-waypoints, planner, driver, driver+guard, lm,
    # driver+lm) or module:Class
    name: str
    ckpt: str | None = None  # driver, driver+lm: the driver's; lm: the LM's
    device: str = "cpu"
    lm_ckpt: str | None = None  # driver+lm: the LM that corrects the driver
    uncertainty_threshold: float = 0.5  # driver+lm: the LM is asked when the driver's uncertainty reaches this
    templates: str | None = None  # lm, driver+lm: the template folder the LM's corpus was described with

    @property
    def mode(self) -> str:
        return self.name if self.name in BUILTIN else "custom"


def _driver(spec: AgentSpec) -> Agent:
    return DriverAgent(spec.ckpt, spec.device)


def _driver_guard(spec: AgentSpec) -> Agent:
    return GuardedDriverAgent(spec.ckpt, spec.device)


def _lm(spec: AgentSpec) -> Agent:
    from .lm_agent import LMAgent

    return LMAgent(spec.ckpt, spec.device, templates=spec.templates)


def _driver_lm(spec: AgentSpec) -> Agent:
    from .lm_agent import DriverLMAgent

    return DriverLMAgent(spec.ckpt, spec.lm_ckpt, spec.device, spec.uncertainty_threshold, spec.templates)


@dataclass(frozen=True)
class _Kind:
    """A built-in agent: how it is made, and what it needs from the command line."""

    make: Callable[[AgentSpec], Agent | None]
    ckpt: str | None = None  # the pd-train kind its --ckpt holds; None: it loads no checkpoint
    lm_ckpt: bool = False  # it needs --lm-ckpt
    templates: bool = False  # it renders prompts (--templates)
    privileged: bool = False  # a diagnostic given the expert's plan (evaluator/ceilings.py), never a driver


def _rule(spec: AgentSpec) -> Agent:
    from .rule_agents import RuleAgent

    return RuleAgent()


def _rule_lights(spec: AgentSpec) -> Agent:
    from .rule_agents import RuleLightsAgent

    return RuleLightsAgent()


def _rule_signs(spec: AgentSpec) -> Agent:
    from .rule_agents import RuleSignsAgent

    return RuleSignsAgent()


def _expert_waypoints(spec: AgentSpec) -> Agent:
    from .ceilings import ExpertWaypointsAgent

    return ExpertWaypointsAgent()


def _planner(spec: AgentSpec) -> Agent:
    from .ceilings import PlannerAgent

    return PlannerAgent(spec.ckpt, spec.device)


KINDS = {
    "expert": _Kind(lambda spec: None),  # the route runner's own
    "rule": _Kind(_rule),
    "rule+lights": _Kind(_rule_lights),
    "rule+signs": _Kind(_rule_signs),
    "expert-waypoints": _Kind(_expert_waypoints, privileged=True),
    "planner": _Kind(_planner, ckpt="planner", privileged=True),
    "driver": _Kind(_driver, ckpt="driver"),
    "driver+guard": _Kind(_driver_guard, ckpt="driver"),
    "lm": _Kind(_lm, ckpt="lm", templates=True),
    "driver+lm": _Kind(_driver_lm, ckpt="driver", lm_ckpt=True, templates=True),
}
BUILTIN = tuple(KINDS)
PRIVILEGED = tuple(name for name, kind in KINDS.items() if kind.privileged)
MODELS = tuple(name for name, kind in KINDS.items() if kind.ckpt)  # the agents that load checkpoints (once per worker)


def check_spec(spec: AgentSpec) -> None:
    """Fail early, in the parent, on an agent that cannot be built."""
    kind = KINDS.get(spec.name)
    if kind is not None and kind.ckpt and not spec.ckpt:
        raise AgentProblem(f"--agent {spec.name} needs --ckpt (a pd-train {kind.ckpt} --out folder)")
    if kind is not None and kind.lm_ckpt and not spec.lm_ckpt:
        raise AgentProblem(f"--agent {spec.name} needs --lm-ckpt (a pd-train lm --out folder, trained with task 3)")
    if spec.templates and not (kind is not None and kind.templates):
        raise AgentProblem(f"--templates {spec.templates}: only the lm and driver+lm agents render prompts")
    if kind is None and ":" not in spec.name:
        raise AgentProblem(f"--agent {spec.name!r}: expected {', '.join(KINDS)} or module:Class")
    make_agent(spec)


def make_agent(spec: AgentSpec) -> Agent | None:
    """The agent for `spec`; None for the expert (the route runner's own)."""
    kind = KINDS.get(spec.name)
    if kind is not None:
        return kind.make(spec)
    module_name, _, class_name = spec.name.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as e:
        raise AgentProblem(f"--agent {spec.name}: cannot import it ({e})") from None
    try:
        agent = cls()
    except Exception as e:  # noqa: BLE001 - the user's class: its failure is named, not a traceback of ours
        raise AgentProblem(f"--agent {spec.name}: constructing it raised {type(e).__name__}: {e}") from None
    if not isinstance(agent, Agent):
        raise AgentProblem(f"--agent {spec.name}: has no setup(plan) and act(observation)")
    return agent


class DriverAgent:
    """A pd-train driver checkpoint: the joint token encoder and the driving model on the camera and LiDAR, its
    waypoints made controls by the waypoint controller."""

    head_decides_below = HEAD_DECIDES_BELOW  # [m/s] trainer.driver.driven_plan

    def __init__(self, ckpt: str, device: str = "cpu"):
        import torch

        from promptdrive.trainer import checkpoint
        from promptdrive.trainer.driver import DrivingModel
        from promptdrive.trainer.presets import Preset

        path, state = trained_checkpoint(ckpt, "driver")
        self.preset = Preset.from_dict(state["preset"])
        self.model = DrivingModel(self.preset.encoder)
        checkpoint.load(path, self.model, None, None)
        self.device = torch.device(device)
        self.model.to(self.device).eval()
        self.state = state
        self.geometry = agent_geometry(state)
        self.checkpoint = str(path)
        self.start_route()

    def setup(self, plan: SparsePlan) -> None:
        self.geometry = agent_geometry(self.state, plan.calibration)
        self.start_route()

    def start_route(self) -> None:
        """What it keeps along a route: the controller's PIDs, the time stood, the distance driven, and where a
        stop sign's stop ended ([m] of the odometer; _past_stop_sign)."""
        self.controller = WaypointController()
        self.clock, self.odometer, self.go_from = StandingClock(), Odometer(), None

    def predict(self, obs: Observation) -> tuple[list, Control, float]:
        """(the waypoints it drives, its control head's control, its uncertainty): what pd-mine records of it."""
        import torch

        from promptdrive.trainer.driver import driven_plan

        stood = self.clock.update(obs.time, obs.speed)
        batch = observation_batch(obs, self.preset, self.geometry, self.device, stood=stood)
        with torch.no_grad():
            out = self.model(batch)
        self.outputs = out  # all of its heads' (driver+guard reads the affordances)
        self.head = {}
        if "target_speed_logits" in out:
            from promptdrive.trainer.driver import target_speed_of

            speed, hold = target_speed_of(out["target_speed_logits"].float())
            self.head = {"head_speed": float(speed[0]), "head_hold": float(hold[0])}
        go_on = np.array([self._past_stop_sign(obs, stood)])
        waypoints = [tuple(map(float, p)) for p in driven_plan(out, batch, go_on, self.head_decides_below)[0]]
        own = Control(*map(float, out["controls"][0].cpu().numpy())).clipped()
        return waypoints, own, float(torch.sigmoid(out["uncertainty_logit"][0]))

    def _past_stop_sign(self, obs: Observation, stood: float) -> bool:
        """Whether a hold is over because a stop sign's stop is: once the car has stood STOP_SIGN_WAIT where its
        cause head blames a stop sign, for STOP_SIGN_GO_M of driving a target-speed hold blamed on the sign is not
        taken. One frame cannot tell a stop sign's wait from its end (the car stands at the same line, and the
        expert's own rule counts the time stood, collector/expert.py); where the head blames anything else, the
        hold stands."""
        from promptdrive.collector.expert import STOP_SIGN_WAIT
        from promptdrive.trainer.data import AFFORDANCE_CAUSES

        driven = self.odometer.update(obs.time, obs.speed).distance
        if "cause_logits" not in self.outputs:
            return False
        blames_sign = AFFORDANCE_CAUSES[int(self.outputs["cause_logits"][0].argmax())] == "stop_sign"
        if self.go_from is not None and driven - self.go_from > STOP_SIGN_GO_M:
            self.go_from = None
        if self.go_from is None and blames_sign and stood >= STOP_SIGN_WAIT:
            self.go_from = driven
        return self.go_from is not None and blames_sign

    def act(self, obs: Observation) -> AgentOutput:
        waypoints, own, uncertainty = self.predict(obs)
        control = Control(*self.controller.control(waypoints, obs.speed))
        return AgentOutput(control, waypoints=waypoints, uncertainty=uncertainty,
                           extra={"own_control": [own.steer, own.throttle, own.brake], **self.head})


class GuardedDriverAgent(DriverAgent):
    """`driver+guard`: the driver's plan, slowed by a hand-written safety layer that reads only the Observation and
    the driver's own heads (docs/evaluation.md): it can slow the plan, never steer it.

    - Obstacles: where the LiDAR shows something in the corridor the plan is about to sweep, the `rule` floor's
      brake (evaluator/rule_agents.py).
    - Lines. A red or yellow light or a stop sign the driver's affordance head sees (encoder.affordance_head) puts a
      stop line where the head says, and so does a red or amber lamp the `rule+lights` floor's lamp finder sees
      where the head sees no light, and a stop plate the `rule+signs` floor's plate finder sees where the head
      sees no sign; a line is remembered along the distance driven (the head loses a sign or a
      light head that the camera no longer shows, close to the line). It stops there, LINE_ERROR_M short (a light's
      line LAMP_STOP_SHORT more, where its lamp stays in view), unless the stop would be harsher than the
      expert's emergency bound when the light is first seen (then it is too late: it goes on, as the expert does
      on yellow). A light's stop ends when the camera shows no red or amber
      lamp for LAMP_CLEAR_S while the car stands (the lamp finder), or after LIGHT_GIVE_UP_S standing (a head
      shows its lamps to its lane too: another road's red can stay in view); a stop sign's once the car has stood in
      its zone STOP_SIGN_WAIT. A line given up is not taken again until the head has not seen one for
      LINE_REARM_S."""

    def setup(self, plan: SparsePlan) -> None:
        super().setup(plan)
        self.setup_guard(plan)

    def setup_guard(self, plan: SparsePlan) -> None:
        from .rule_agents import RuleSignsAgent

        self.floor = RuleSignsAgent()  # its LiDAR corridor, its lamp and its plate finders are read, never its plan
        self.floor.setup(plan)
        self.outputs: dict = {}
        self.head: dict = {}  # the target-speed head's answer, logged (predict sets it)
        self.odometer = Odometer()
        self.lines = {"light": _Line(), "stop_sign": _Line()}

    def act(self, obs: Observation) -> AgentOutput:
        from promptdrive.common.controller import capped_plan

        from .rule_agents import plan_curvature, speed_at_gap

        waypoints, own, uncertainty = self.predict(obs)
        limits = []  # (the speed it allows, the reason, the gap [m])
        gap = self.floor.obstacle_gap(obs, plan_curvature(waypoints))
        if gap is not None:
            limits.append((speed_at_gap(gap), "lidar", gap))
        limits += self._line_limits(obs)
        guarded, extra = waypoints, {"own_control": [own.steer, own.throttle, own.brake], **self.head}
        if limits:
            speed, reason, gap = min(limits)
            guarded = capped_plan(waypoints, speed)
            # logged as the proposal the guard replaced (collector/logformat.AgentFrame)
            extra.update(guard_reason=reason, guard_gap_m=gap, guard_speed=speed,
                         proposal=list(WaypointController().control(waypoints, obs.speed)),
                         proposal_waypoints=waypoints)
        control = Control(*self.controller.control(guarded, obs.speed))
        return AgentOutput(control, waypoints=guarded, uncertainty=uncertainty, extra=extra)

    def _line_limits(self, obs: Observation) -> list[tuple[float, str, float]]:
        """The stop lines its affordance head or the lamp finder has seen, as (speed allowed, reason, distance to
        the line [m])."""
        import torch

        from promptdrive.collector.expert import COMFORT_DECEL, HARSH_DECEL, STOP_LINE_MARGIN, STOP_SIGN_WAIT
        from promptdrive.collector.routes import STOP_ZONE  # the infraction monitor's stop-sign zone
        from promptdrive.common.definitions import STANDING_SPEED
        from promptdrive.trainer.data import AFFORDANCE_REACH_M

        from .rule_agents import LAMP_STOP_SHORT, LIGHT_GIVE_UP_S

        odometer = self.odometer.update(obs.time, obs.speed)
        dt, driven = odometer.dt, odometer.distance
        if "affordance_logits" in self.outputs:
            seen = (torch.sigmoid(self.outputs["affordance_logits"][0, :2]) > 0.5).tolist()
            distances = [float(v) * reach for v, reach in zip(self.outputs["affordance_distances"][0],
                                                               AFFORDANCE_REACH_M)]
        else:
            seen, distances = [False, False], [0.0, 0.0]
        lamp = self.floor.lamp_line(obs)  # the rule+lights floor's: a red or amber lamp on the kerb side
        if lamp is not None and lamp >= 0.0 and not seen[0]:
            seen[0], distances[0] = True, lamp  # a lamp the head missed (one behind the bumper is passed)
        plate = self.floor.sign_line(obs)  # the rule+signs floor's: a stop plate facing the car on the kerb side
        if plate is not None and plate >= 0.0 and not seen[1]:
            seen[1], distances[1] = True, plate
        standing = obs.speed < STANDING_SPEED
        limits = []
        for (name, line), now_seen, distance in zip(self.lines.items(), seen, distances):
            line.unseen = 0.0 if now_seen else line.unseen + dt
            if line.given_up and line.unseen >= LINE_REARM_S:
                line.given_up = False
            if now_seen and not line.given_up:
                if line.at is None and name == "light" and obs.speed ** 2 / (
                        2.0 * max(distance - STOP_LINE_MARGIN, 0.1)) > HARSH_DECEL:
                    line.given_up = True  # too late to stop for it: on through it
                    continue
                # A light's stop is stood LAMP_STOP_SHORT short of its line, where rule+lights stands: its lamp
                # stays in view there, and its going out is what ends the stop (from 1.7 m the lamp left the view
                # while red, and the car drove into the junction).
                line.at = driven + distance - (LAMP_STOP_SHORT if name == "light" else 0.0)
            if line.at is None:
                continue
            left = line.at - driven
            if name == "light":
                line.clear = line.clear + dt if lamp is None else 0.0
                line.stood = line.stood + dt if standing else 0.0
                # (a sum of ticks) A red longer than a whole signal cycle is a lamp that is not the car's.
                done = (line.clear >= LAMP_CLEAR_S - 1e-6 and standing) or line.stood >= LIGHT_GIVE_UP_S
            else:
                line.stood = line.stood + dt if standing and left < STOP_ZONE else 0.0
                done = line.stood >= STOP_SIGN_WAIT - 1e-6
            if done or left < -LINE_PASSED_M:
                line.at, line.given_up, line.stood, line.clear = None, True, 0.0, 0.0
                continue
            # Short of the line by the expert's margin and the head's error.
            allowed = math.sqrt(2.0 * COMFORT_DECEL * max(left - STOP_LINE_MARGIN - LINE_ERROR_M, 0.0))
            limits.append((allowed, name, left))
        return limits


@dataclass
class _Line:
    """A stop line driver+guard's head has seen: where along the way [m], and how its stop is going."""

    at: float | None = None  # [m] of the distance driven where it lies; None: none held
    unseen: float = 0.0  # [s] since the head last saw one
    stood: float = 0.0  # [s] standing: in a stop sign's zone, or held by a light
    clear: float = 0.0  # [s] since the camera last showed a red or amber lamp
    given_up: bool = False  # stopped for (or too late for): not held again until LINE_REARM_S unseen


STOP_SIGN_GO_M = 5.0  # [m] a driver that stood its stop at a sign goes on this far before the sign holds it again
LINE_ERROR_M = 1.5  # [m] a line is stopped at this much short of where the head puts it (its error: ~0.3-1 m)
LINE_REARM_S = 2.0  # [s] the head's flag off this long: the next light or sign seen is a new one
LINE_PASSED_M = 3.0  # [m] past where the line was held: it is behind
LAMP_CLEAR_S = 1.0  # [s] without a red or amber lamp in the camera: the light's stop ends


def model_digest(spec: AgentSpec) -> str | None:
    """A digest of the files of the model(s) `spec` loads (the newest checkpoint of each --ckpt / --lm-ckpt
    folder, or a planner's weights) and, for an LM, of the templates it renders; None for an agent that loads
    none: what a resume must find unchanged."""
    from promptdrive.common.hashing import json_digest, sha256_of

    files: dict[str, str] = {}
    for flag, folder in (("ckpt", spec.ckpt), ("lm_ckpt", spec.lm_ckpt)):
        if not folder or KINDS.get(spec.name) is None:
            continue
        root = Path(folder)
        if (root / "planner.pt").is_file():
            step = root
        else:
            from promptdrive.trainer import checkpoint

            step = checkpoint.latest(root)
            if step is None:
                continue
        for f in sorted(p for p in step.iterdir() if p.is_file()):
            files[f"{flag}/{f.name}"] = sha256_of(f)
    kind = KINDS.get(spec.name)
    if files and kind is not None and kind.templates:  # an LM's prompts are part of the model it is
        from promptdrive.descriptor.render import load_templates

        try:
            files.update({f"templates/{n}": t.sha256 for n, t in sorted(load_templates(spec.templates).items())})
        except PromptDriveError:
            pass  # the agent's own check names the folder
    return json_digest(files, length=64) if files else None


def trained_checkpoint(ckpt: str, kind: str):
    """(the newest checkpoint's path, its state.json) of a pd-train `kind` --out folder; AgentProblem otherwise."""
    from promptdrive.trainer import checkpoint

    path = checkpoint.latest(ckpt) if ckpt else None
    if path is None:
        raise AgentProblem(f"--ckpt {ckpt}: no checkpoint (expected a pd-train {kind} --out folder)")
    state = checkpoint.read_state(path)
    if state.get("kind") != kind:
        raise AgentProblem(f"--ckpt {ckpt}: a checkpoint of {state.get('kind')!r}, --agent {kind} needs a {kind}")
    return path, state


def _scene_version(calibration: dict | None) -> int | None:
    """The version of what a calibration's camera drew (1 before it was recorded); None without a camera."""
    camera = (calibration or {}).get("camera")
    return None if not camera else int(camera.get("scene_version", 1))


def agent_geometry(state: dict, calibration: dict | None = None):
    """How a checkpoint's agent decodes observations (a trainer.data.CorpusGeometry): with the route's sensor
    calibration (its plan's) when given, else the one the checkpoint was trained on, and with the BEV grid and the
    command vocabulary of its training corpus (state.json's `geometry`). A checkpoint from before they were recorded
    was trained with the collector's vocabulary and TransFuser's grid; it needs a route's calibration (None until
    setup)."""
    from promptdrive.common.definitions import COMMAND_NAMES
    from promptdrive.collector.sensors.codecs import CalibrationError
    from promptdrive.trainer.data import CorpusGeometry

    trained = state.get("geometry") or {}
    sensors = calibration or trained.get("sensors")
    if sensors is None:
        return None
    seen, drawn = _scene_version(trained.get("sensors")), _scene_version(calibration)
    if seen is not None and drawn is not None and seen != drawn:
        raise AgentProblem(f"the checkpoint's encoder was trained on camera images of scene version {seen}; this "
                           f"route's camera draws version {drawn} (collector.sensors.rig.SCENE_VERSION): train it "
                           f"on a collection of this version")
    try:
        geometry = CorpusGeometry.of(sensors, trained.get("commands") or COMMAND_NAMES, trained.get("bev_grid"))
    except CalibrationError as e:
        raise AgentProblem(f"the sensor calibration: {e}") from None
    misfit = geometry.misfit()
    if misfit:
        raise AgentProblem(f"the checkpoint's encoder cannot read these sensors: {misfit}")
    return geometry


def observation_batch(obs: Observation, preset, geometry, device, stood: float = 0.0) -> dict:
    """One observation as the trainer's batch of one row (the corpus row a frame would have become, without its
    labels), decoded with `geometry` (agent_geometry), on `device`: what the driver and the LM's encoder read.
    `stood` [s]: how long the car has stood still (a StandingClock's)."""
    import torch

    from promptdrive.trainer.data import collate, decode_row

    if geometry is None:
        raise AgentProblem("the checkpoint records no sensor geometry: set the agent up with a route's plan first")
    if obs.camera_jpeg is None or obs.range_cm is None:
        raise AgentProblem("the agent needs the camera and the LiDAR (evaluate with --sensors all)")
    row = {"sample_id": live_sample_id(obs.time), "camera": {"bytes": obs.camera_jpeg},
           "lidar_range_cm": obs.range_cm.astype("<u2").tobytes(), "waypoints": [[0.0, 0.0]] * 4,
           "far_target": list(obs.target_point), "waypoints_valid": 0, "speed": obs.speed,
           "command": obs.command, "steer": 0.0, "throttle": 0.0, "brake": 0.0, "error": None,
           "prev_steer": obs.last_control.steer, "prev_throttle": obs.last_control.throttle,
           "prev_brake": obs.last_control.brake, "stood_s": stood}
    batch = collate([decode_row(row, preset.encoder.lidar_input, geometry, 0.0)])
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}
