"""The descriptor: golden text of a committed log, and the truth of every description against the log."""

import re
from pathlib import Path

import numpy as np
import pytest

from promptdrive.collector.reader import RouteLog
from promptdrive.descriptor.codec import NumberCodec
from promptdrive.descriptor.facts import facts_of
from promptdrive.descriptor.language import BEARING_TEXT, WEATHER_TEXT
from promptdrive.descriptor.lint import SAMPLE_LOGS, consistency
from promptdrive.descriptor.render import COMMAND_TEXT, Renderer, TemplateProblem

GOLDEN = Path(__file__).parent / "data" / "golden"
SAMPLE_LOG = SAMPLE_LOGS[0]  # the small real log shipped for the template lint
codec = NumberCodec()


def r32(kind: str, value: float) -> float:
    """The value as its float32 column stores it, at the codec's precision: what the text must say."""
    return codec.rounded(kind, np.float32(value))


def golden_text(log_path: Path, renderer: Renderer) -> str:
    """Every frame's system, prompt and target, as the golden file holds them."""
    parts = []
    for frame in RouteLog(log_path).frames():
        text = renderer.render(facts_of(frame))
        parts.append(f"=== frame {frame.index} ===\n[system]\n{text.system}\n[prompt]\n{text.prompt}\n"
                     f"[target]\n{text.target}\n")
    return "".join(parts)


def test_golden_log_renders_byte_for_byte():
    # Regenerate after an intended change of templates or facts:
    #   python -c "from tests.test_descriptor import *; (GOLDEN / 'route-00000.txt').write_text(golden_text(
    #   SAMPLE_LOG, Renderer()))"
    expected = (GOLDEN / "route-00000.txt").read_text()
    assert golden_text(SAMPLE_LOG, Renderer()) == expected


GOLDEN_TASK_FRAMES = (10, 40, 70)  # a start, a cruise and a stop of the sample log


def golden_task_text(log_path: Path, renderer: Renderer) -> str:
    """One task-2 row and two task-3 rows (a correction of every kind, and the same frame kept) of a few frames, as
    the golden file holds them. The proposal errs in every part the rule measures: the pedals swapped, the steer
    pushed right, the path at 40 % (the rule fires where that is far enough off)."""
    from promptdrive.descriptor.facts import Proposal
    from promptdrive.descriptor.tasks import rule_parts
    from promptdrive.datasets.mined import ErrorRule

    parts = []
    for frame in RouteLog(log_path).frames():
        if frame.index not in GOLDEN_TASK_FRAMES:
            continue
        facts = facts_of(frame)
        throttle, brake = (0.0, 0.8) if facts.brake == 0 else (0.6, 0.0)
        proposal = Proposal.of([(0.4 * x, 0.4 * y) for x, y in facts.waypoints], facts.steer - 0.3, throttle, brake,
                               facts.steer, facts.throttle, facts.brake, 0.7)
        fired = rule_parts(ErrorRule(), facts, proposal)
        for task, rule in ((2, fired), (3, fired), (3, "")):
            text = renderer.render_task(facts, task, proposal, rule)
            parts.append(f"=== frame {frame.index} task {task} rule {rule!r} ===\n[prompt]\n{text.prompt}\n"
                         f"[target]\n{text.target}\n")
    return "".join(parts)


def test_golden_task_rows_render_byte_for_byte():
    # Regenerate after an intended change of the task templates or the correction wording:
    #   python -c "from tests.test_descriptor import *; (GOLDEN / 'route-00000-tasks.txt').write_text(
    #   golden_task_text(SAMPLE_LOG, Renderer()))"
    expected = (GOLDEN / "route-00000-tasks.txt").read_text()
    assert golden_task_text(SAMPLE_LOG, Renderer()) == expected
    assert expected.count("task 2 rule") == expected.count("task 3 rule ''") == len(GOLDEN_TASK_FRAMES)


@pytest.fixture(scope="module")
def frames():
    return list(RouteLog(SAMPLE_LOG).frames())


def test_every_description_is_true(frames):
    renderer = Renderer()
    for frame in frames:
        facts = facts_of(frame)
        text = renderer.render(facts)
        got = codec.parse(text.target)
        # The action: waypoints and controls as the log has them, at the codec's precision.
        assert got.missing == [] and got.problems == []
        assert got.waypoints == [tuple(r32("waypoint", v) for v in p) for p in frame.waypoints]
        assert (got.steer, got.throttle, got.brake) == tuple(
            r32("control", v) for v in (frame.ego.steer, frame.ego.throttle, frame.ego.brake))
        # The self status: speed, the previous tick's control (never the label), the target point; the command.
        status = codec.parse(text.prompt)
        assert status.speed == r32("speed", frame.ego.speed)
        assert status.previous == tuple(r32("control", v) for v in (
            frame.ego.prev_steer, frame.ego.prev_throttle, frame.ego.prev_brake))
        assert status.target_point == tuple(r32("waypoint", v) for v in frame.plan.far_target)
        assert COMMAND_TEXT[frame.plan.command_name] in text.prompt
        # Every object mentioned is in the log with that class, bearing and distance.
        mentioned = re.findall(r"(car|truck|bus|bicycle|motorcycle|pedestrian) ([a-z -]+?) at (\d+\.\d) m; ",
                               text.target.replace(",", ";") + "; ")
        assert len(mentioned) >= len(facts.objects)
        for o in facts.objects:
            logged = next(x for x in frame.objects if x.id == o.id)
            said = f"{logged.cls} {BEARING_TEXT[o.bearing]} at {codec.distance(np.float32(logged.distance))}"
            assert said in text.target
        light = frame.affordances.traffic_light
        if light is None:
            assert "traffic light" not in text.target
        else:
            assert f"{light['state']} traffic light in {codec.distance(np.float32(light['distance']))}" in text.target
        assert WEATHER_TEXT[frame.weather] in text.target
        assert all(problem == "" for _, problem in consistency(facts, text, codec))


def test_the_prompt_never_holds_the_label():
    """The prompt's control is the previous tick's by construction: where the expert changes its action between two
    ticks, the prompt's numbers differ from the target's; nowhere does the prompt hold the frame's controls unless
    the previous tick's were the same."""
    renderer = Renderer()
    changed = 0
    for frame in RouteLog(SAMPLE_LOG).frames():
        e = frame.ego
        text = renderer.render(facts_of(frame))
        previous = codec.parse(text.prompt).previous
        label = tuple(r32("control", v) for v in (e.steer, e.throttle, e.brake))
        assert previous == tuple(r32("control", v) for v in (e.prev_steer, e.prev_throttle, e.prev_brake))
        if (e.prev_steer, e.prev_throttle, e.prev_brake) != (e.steer, e.throttle, e.brake) and previous != label:
            changed += 1
            assert codec.controls(*label) not in text.prompt
        assert codec.parse(text.target).throttle == label[1]  # the target's controls are the label's
    assert changed >= 5  # the sample log brakes, holds and starts again
    first = next(RouteLog(SAMPLE_LOG).frames())
    assert (first.ego.prev_throttle, first.ego.prev_brake) == (0.0, 0.0) and first.ego.throttle > 0


def test_golden_log_covers_the_interesting_cases(frames):
    reasons = {facts_of(f).reason for f in frames}
    assert {"accelerate:lane", "keep:lane", "brake:red_light", "hold:red_light"} <= reasons
    assert any(f.affordances.traffic_light for f in frames) and any(f.objects for f in frames)
    assert any(f.waypoints_valid < 4 for f in frames)


def test_phrasings_vary_by_sample_and_stay_fixed_per_sample(frames):
    renderer = Renderer()
    variants = {renderer.render(facts_of(f)).variants["prompt"] for f in frames}
    assert len(variants) == renderer.templates["prompt"].variants
    once = renderer.render(facts_of(frames[3]))
    assert once == renderer.render(facts_of(frames[3]))


def test_undefined_variables_and_unsafe_templates_are_errors(tmp_path, frames):
    for name in ("system", "prompt", "target"):
        (tmp_path / f"{name}.j2").write_text((Path(Renderer().templates[name].path)).read_text())
    (tmp_path / "target.j2").write_text("{#- id: target  version: 2  variants: 1 -#}{{ f.no_such_field }}")
    with pytest.raises(TemplateProblem, match="target.j2"):
        Renderer(tmp_path).render(facts_of(frames[0]))
    (tmp_path / "target.j2").write_text("{#- id: target  version: 2  variants: 1 -#}{{ ''.__class__.__mro__ }}")
    with pytest.raises(TemplateProblem, match="target.j2"):
        Renderer(tmp_path).render(facts_of(frames[0]))
    (tmp_path / "target.j2").write_text("no header")
    with pytest.raises(TemplateProblem, match="no header comment"):
        Renderer(tmp_path)


def test_lint_passes_the_shipped_templates_and_catches_broken_ones(tmp_path, capsys):
    from promptdrive.descriptor.pd_describe import main

    assert main(["--lint"]) == 0
    assert "lint: ok" in capsys.readouterr().out
    for name in ("system", "prompt", "target"):
        (tmp_path / f"{name}.j2").write_text(Renderer().templates[name].source)
    # A target that forgets the controls, and a prompt that drops the token placeholder and leaks a brace.
    target = Renderer().templates["target"].source.replace("; {{ codec.controls(f.steer, f.throttle, f.brake) }}", "")
    target = target.replace(", with {{ codec.controls(f.steer, f.throttle, f.brake) }}", "")
    (tmp_path / "target.j2").write_text(target)
    (tmp_path / "prompt.j2").write_text(Renderer().templates["prompt"].source.replace("{{ mm_tokens }}", "{{ '{{' }}"))
    assert main(["--lint", "--templates", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "cannot read back ['steer', 'throttle', 'brake']" in out
    assert "no <mm_tokens> placeholder" in out and "unrendered '{{'" in out
