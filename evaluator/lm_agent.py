"""The `lm` and `driver+lm` agents: a pd-train lm checkpoint drives from the corpus's own prompts
(docs/evaluation.md).

`lm`: each call renders the system text and the prompt from what the car knows (its speed, the previous control,
the target point, the command), generates the target greedily and parses it with the number codec. An answer the
codec cannot read is counted and the car brakes. The paper's re-query rule: when the controls that the waypoint
controller makes of the answer's waypoints disagree with the answer's own controls (Σ|Δ| over REQUERY_DISAGREEMENT,
common/definitions.py), the LM is asked once more with the task-2 (re-query) prompt, which gives that answer and
the disagreement, as the corpus does; if they still disagree, the waypoints lead.

`driver+lm`: the driver drives (its waypoints through the PID); when its uncertainty head reaches the threshold,
the LM is given the driver's proposal in the task-3 (correction) prompt and its answer drives instead, under the
same agreement rule (its controls, or its waypoints' where they disagree). An unreadable correction leaves the
driver's control.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from promptdrive.collector.agent import AgentOutput, Observation, SparsePlan
from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController
from promptdrive.common.definitions import REQUERY_DISAGREEMENT, disagreement, live_sample_id

from .agents import AgentProblem, agent_geometry, observation_batch, trained_checkpoint

MAX_NEW_TOKENS = 256  # a target is about 120-200 tokens of the corpus's BPE
BRAKE = Control(0.0, 0.0, 1.0)  # what the car does when the answer cannot be read


def disagree(a: Control, b: Control) -> bool:
    """Whether an answer's controls and its waypoints' are apart by more than the re-query trigger: the disagreement
    the corpus's task-2 prompts state, and over which its task-2 rows are drawn (descriptor/tasks.py)."""
    return disagreement((a.steer, a.throttle, a.brake), (b.steer, b.throttle, b.brake)) > REQUERY_DISAGREEMENT


def proposal_of(waypoints, own: Control, led: Control):
    """An answer (or a driver's output) as the task-2/3 templates give it: waypoints, own and PID controls."""
    from promptdrive.descriptor.facts import Proposal

    return Proposal.of(waypoints, own.steer, own.throttle, own.brake, led.steer, led.throttle, led.brake)


def context_of(obs: Observation):
    """What the car knows before it acts, as the templates read it (Renderer.render_context)."""
    from promptdrive.descriptor.facts import f32

    return SimpleNamespace(
        sample_id=live_sample_id(obs.time), speed=f32(obs.speed), prev_steer=f32(obs.last_control.steer),
        prev_throttle=f32(obs.last_control.throttle), prev_brake=f32(obs.last_control.brake),
        target_x=f32(obs.target_point[0]), target_y=f32(obs.target_point[1]), command=obs.command)


# The templates whose text an agent renders (the targets are the LM's to write): the ones it was trained on.
LM_TEMPLATES = ("system", "prompt", "requery")  # lm: a drive prompt, and its re-query
CORRECTION_TEMPLATES = ("correction",)  # driver+lm adds the correction prompt


def check_templates(renderer, trained: dict | None, templates: str | Path | None, names: tuple[str, ...]) -> None:
    """AgentProblem naming --templates where the renderer's templates `names` are not the ones the checkpoint's
    corpus was described with (its state.json's `templates`, from the corpus's info.json; None: not recorded,
    unchecked)."""
    folder = f"--templates {templates}" if templates else "the shipped prompts/ (no --templates)"
    for name in names:
        want = (trained or {}).get(name, {}).get("sha256")
        have = renderer.templates.get(name)
        if want and (have is None or have.sha256 != want):
            raise AgentProblem(
                f"{folder}: {name}.j2 is not the template the LM was trained on (its corpus recorded "
                f"sha256 {want[:12]}…, {'this folder has none' if have is None else f'this one is {have.sha256[:12]}…'}"
                "); pass the folder the corpus was described with (pd-describe --templates)")


class LMAgent:
    def __init__(self, ckpt: str, device: str = "cpu", requery: bool = True, templates: str | Path | None = None,
                 renders: bool = True):
        """`renders` False: it answers prompts given to it (pd-eval offline's corpus rows), so its templates go
        unchecked."""
        import torch

        from promptdrive.descriptor.render import Renderer, TemplateProblem
        from promptdrive.trainer import checkpoint
        from promptdrive.trainer.lm import HFCausalLM, MultiModalLM, TextTokenizer, TinyCausalLM, load_hf_tokenizer
        from promptdrive.trainer.loop import TOKENIZER_FILE
        from promptdrive.trainer.presets import Preset

        path, state = trained_checkpoint(ckpt, "lm")
        self.preset = Preset.from_dict(state["preset"])
        lm_path = state.get("lm_path")
        tokenizer = load_hf_tokenizer(lm_path) if lm_path else TextTokenizer.load(Path(ckpt) / TOKENIZER_FILE)
        lm = HFCausalLM(lm_path, tokenizer) if lm_path else TinyCausalLM(self.preset.lm, len(tokenizer))
        self.model = MultiModalLM(self.preset.encoder, lm, tokenizer)
        checkpoint.load(path, self.model, None, None)
        self.device = torch.device(device)
        self.model.to(self.device).eval()
        self.tokenizer = tokenizer
        try:
            self.renderer = Renderer(templates)
            self.renderer.require_tasks()  # re-queries speak task 2
        except TemplateProblem as e:
            raise AgentProblem(f"--templates {templates or 'default'}: {e}") from None
        if renders:
            check_templates(self.renderer, state.get("templates"), templates, LM_TEMPLATES)
        self.codec = self.renderer.codec
        self.state = state
        self.geometry = agent_geometry(state)
        self.requery = requery
        self.checkpoint = str(path)

    def setup(self, plan: SparsePlan) -> None:
        self.geometry = agent_geometry(self.state, plan.calibration)

    def _answer(self, joint, system: str, prompt: str) -> str:
        ids = self.model.context_ids(system, prompt)
        room = MAX_NEW_TOKENS
        if not self.state.get("lm_path"):  # the built-in LM's positions end at its max_len
            room = min(room, self.preset.lm.max_len - self.model.num_prefix_tokens - len(ids))
        if room <= 0:
            return ""  # no room to answer: unreadable, counted as such
        return self.tokenizer.decode(self.model.generate([ids], joint, room)[0])

    def _read(self, text: str, speed: float) -> tuple[Control, Control, list] | None:
        """(the answer's controls, the PID's controls of its waypoints, the waypoints), or None if unreadable."""
        parsed = self.codec.parse(text)
        if parsed.missing or parsed.problems:
            return None
        own = Control(parsed.steer, parsed.throttle, parsed.brake).clipped()
        # The waypoints' controls from a fresh PID, as pd-mine computes the corpus's (a frame alone, no history).
        return own, Control(*WaypointController().control(parsed.waypoints, speed)), parsed.waypoints

    def act(self, obs: Observation) -> AgentOutput:
        import torch

        context = context_of(obs)
        system, prompt = self.renderer.render_context(context)
        with torch.no_grad():
            joint = self.model.encoder(observation_batch(obs, self.preset, self.geometry, self.device))
            text = self._answer(joint, system, prompt)
            read = self._read(text, obs.speed)
            if read is None:
                return AgentOutput(BRAKE, text=text, parse_failed=True)
            return self.agreed(joint, context, obs.speed, text, read)

    def agreed(self, joint, context, speed: float, text: str, read: tuple) -> AgentOutput:
        """The re-query rule on a readable answer: its controls where they agree with its waypoints', else one
        task-2 re-query, else the waypoints lead."""
        own, led, waypoints = read
        requeries = 0
        if self.requery and disagree(own, led):
            requeries = 1
            system, prompt = self.renderer.render_task_context(context, 2, proposal_of(waypoints, own, led))
            text = self._answer(joint, system, prompt)
            again = self._read(text, speed)
            if again is not None:
                own, led, waypoints = again
            control = own if again is not None and not disagree(own, led) else led
        else:
            control = own
        return AgentOutput(control, waypoints=[tuple(map(float, p)) for p in waypoints], text=text,
                           requeries=requeries)


class DriverLMAgent:
    """driver+lm (module docstring): the driver drives, the LM corrects it where the driver is uncertain."""

    def __init__(self, driver_ckpt: str, lm_ckpt: str, device: str = "cpu", threshold: float = 0.5,
                 templates: str | Path | None = None):
        from .agents import DriverAgent

        self.driver = DriverAgent(driver_ckpt, device)
        self.lm = LMAgent(lm_ckpt, device, templates=templates)
        check_templates(self.lm.renderer, self.lm.state.get("templates"), templates, CORRECTION_TEMPLATES)
        self.threshold = threshold

    def setup(self, plan: SparsePlan) -> None:
        self.driver.setup(plan)
        self.lm.setup(plan)

    def act(self, obs: Observation) -> AgentOutput:
        import torch

        waypoints, own, uncertainty = self.driver.predict(obs)
        control = Control(*self.driver.controller.control(waypoints, obs.speed))  # the driver's own, with its history
        if uncertainty < self.threshold:
            return AgentOutput(control, waypoints=waypoints, uncertainty=uncertainty)
        lm = self.lm
        context = context_of(obs)
        # As the corpus's proposals have it (pd-mine): a fresh PID.
        pid = Control(*WaypointController().control(waypoints, obs.speed))
        system, prompt = lm.renderer.render_task_context(context, 3, proposal_of(waypoints, own, pid))
        with torch.no_grad():
            joint = lm.model.encoder(observation_batch(obs, lm.preset, lm.geometry, lm.device))
            text = lm._answer(joint, system, prompt)
            read = lm._read(text, obs.speed)
            proposal = {"proposal": [control.steer, control.throttle, control.brake],
                        "proposal_waypoints": [tuple(p) for p in waypoints]}  # what the answer replaces (logged)
            if read is None:  # the correction is unreadable: the driver's own action stands
                return AgentOutput(control, waypoints=waypoints, text=text, uncertainty=uncertainty,
                                   parse_failed=True, uncertainty_triggered=True, extra=proposal)
            out = lm.agreed(joint, context, obs.speed, text, read)
        out.uncertainty, out.uncertainty_triggered = uncertainty, True
        out.extra.update(proposal)
        return out
