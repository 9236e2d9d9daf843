"""Driving language v2 on real dense routes: what the text teaches agrees with the numbers beside it.

No label in the prompt, reasons led by what the controls do, one distance per actor, nothing behind called crossing
or oncoming, every number equal to its column, the lint counting each check over a whole run."""

import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.reader import RouteLog
from promptdrive.datasets.format import CORPUS_VERSION, open_corpus
from promptdrive.descriptor.codec import NumberCodec
from promptdrive.descriptor.facts import AHEAD_BEARINGS, action_of, facts_of, is_cruising
from promptdrive.descriptor.language import (
    ACTION_CONTROLS, REASON_LEADS, object_name, object_text, reason_lead, reason_text,
)
from promptdrive.descriptor.lint import consistency
from promptdrive.descriptor.pd_describe import main
from promptdrive.descriptor.render import Renderer

codec = NumberCodec()


@pytest.fixture(scope="module")
def dense(tmp_path_factory):
    """Three dense urban routes: queues, crossings, lights, pedestrians."""
    run = tmp_path_factory.mktemp("language") / "run"
    collect(CollectConfig(routes=4, towns=["grid-v1", "spider-v1", "random-v1"], route_length=250.0, seed=2,
                          density="high", sensors="none"), run, 2, quiet=True)
    return run


@pytest.fixture(scope="module")
def frames(dense):
    out = []
    for path in sorted((dense / "routes").glob("*.mcap")):
        out += list(RouteLog(path).frames())
    assert len(out) > 200
    return out


@pytest.fixture(scope="module")
def described(frames):
    renderer = Renderer()
    return [(frame, facts, renderer.render(facts)) for frame in frames for facts in [facts_of(frame)]]


def test_reasons_are_led_by_what_the_controls_do(described):
    kinds = set()
    for _, facts, text in described:
        said = [codec.rounded("control", v) for v in (facts.steer, facts.throttle, facts.brake)]  # as the text has it
        action = action_of(*said, facts.speed, facts.target_speed)
        throttle_on, brake_on = ACTION_CONTROLS[action]
        assert (said[1] > 0, said[2] > 0) == (throttle_on, brake_on), facts.sample_id
        reason = reason_text(facts, codec)
        lead = reason_lead(reason)
        assert lead is not None and action in REASON_LEADS[lead], (reason, action)
        assert reason in text.target
        if action != "brake" and action != "hold":
            assert not reason.startswith(("braking", "stopped", "waiting")), reason
        kinds.add(facts.reason)
    # The dense run exercises more than cruising: lights, turns, yielding, the goal, braking and holding.
    assert {"keep:lane", "accelerate:lane", "brake:goal"} <= kinds
    assert any(k.startswith("hold:") for k in kinds) and any(k.startswith("brake:turn") for k in kinds)
    assert any(k.endswith(":yield") for k in kinds) and any(k.endswith(":follow") for k in kinds)


def test_the_yield_target_is_described_and_has_one_distance(described):
    checked = 0
    for frame, facts, text in described:
        if frame.cause not in ("follow", "yield") or not frame.blocker_id:
            continue
        logged = {o.id for o in frame.objects if o.cls != "static"}
        if frame.blocker_id not in logged:
            continue
        assert facts.cause_id == frame.blocker_id  # always among the objects described
        o = next(o for o in facts.objects if o.id == facts.cause_id)
        name = object_name(o, codec)
        assert text.target.count(name) >= 2  # in perception and in the reason, with the same distance
        pattern = rf"{o.cls} {re.escape(name.split(' at ')[0].split(' ', 1)[1])} at (\d+\.\d) m"
        assert set(re.findall(pattern, text.target)) >= {codec.number(o.distance, 1)}
        checked += 1
    assert checked >= 5


def test_nothing_behind_or_beside_is_crossing_or_oncoming(described):
    behind = 0
    for _, facts, _ in described:
        for o in facts.objects:
            said = object_text(o, codec)
            if o.x < 0:
                assert o.bearing not in AHEAD_BEARINGS
            if o.bearing not in AHEAD_BEARINGS:
                behind += 1
                assert "crossing from" not in said and "oncoming" not in said, said
    assert behind >= 20


def test_every_check_of_the_lint_passes_on_every_frame(described):
    for _, facts, text in described:
        problems = [(check, p) for check, p in consistency(facts, text, codec) if p]
        assert not problems, (facts.sample_id, problems)


def test_lint_reports_the_consistency_counts_of_a_run(dense, capsys):
    assert main(["--lint", str(dense)]) == 0
    out = capsys.readouterr().out
    counts = dict(re.findall(r"(\w[\w ]*?) (\d+)/\d+ ok", out.split("consistency: ")[1].splitlines()[0]))
    assert int(counts["reason"]) > 200 and int(counts["objects"]) > 100 and int(counts["relations"]) > 20
    assert "lint: ok" in out


def test_lint_catches_a_reason_that_contradicts_the_controls(dense, tmp_path, capsys):
    renderer = Renderer()
    for name in ("system", "prompt"):
        (tmp_path / f"{name}.j2").write_text(renderer.templates[name].source)
    (tmp_path / "target.j2").write_text(
        "{#- id: target  version: 9  variants: 1 -#}\n"
        "Action: {{ codec.waypoints(f.waypoints) }}; {{ codec.controls(f.steer, f.throttle, f.brake) }}.\n"
        "Reason: braking for the red light in 5.0 m; {{ weather_text[f.weather] }}.")
    assert main(["--lint", str(dense), "--templates", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert re.search(r"reason (\d+)/(\d+) ok", out).group(1) != re.search(r"reason (\d+)/(\d+) ok", out).group(2)
    assert "'braking' with" in out and "lights" in out


@pytest.fixture(scope="module")
def corpus(dense, tmp_path_factory):
    out = tmp_path_factory.mktemp("language-corpus") / "corpus"
    assert main([str(dense), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    return out


def rows_of(corpus, columns=None):
    info = open_corpus(corpus)
    rows = []
    for shard in info.shards:
        rows += pq.read_table(corpus / shard["path"], columns=columns).to_pylist()
    return rows


def test_every_number_in_the_text_equals_its_column(corpus):
    rows = rows_of(corpus, ["sample_id", "prompt", "target", "speed", "far_target", "waypoints", "steer",
                            "throttle", "brake", "prev_steer", "prev_throttle", "prev_brake", "facts"])
    assert len(rows) > 200
    for row in rows:
        prompt, target = codec.parse(row["prompt"]), codec.parse(row["target"])
        assert prompt.speed == codec.rounded("speed", row["speed"])
        assert prompt.previous == tuple(codec.rounded("control", row[k])
                                        for k in ("prev_steer", "prev_throttle", "prev_brake"))
        assert prompt.target_point == tuple(codec.rounded("waypoint", v) for v in row["far_target"])
        assert target.waypoints == [tuple(codec.rounded("waypoint", v) for v in p) for p in row["waypoints"]]
        assert (target.steer, target.throttle, target.brake) == tuple(
            codec.rounded("control", row[k]) for k in ("steer", "throttle", "brake"))
        for o in row["facts"]["objects"]:
            assert f" at {codec.distance(o['distance'])}" in row["target"]
        light = row["facts"]["traffic_light_distance"]
        if light is not None:
            assert f"traffic light in {codec.distance(light)}" in row["target"]


def test_the_prompt_never_holds_a_control_of_its_own_frame(corpus):
    rows = rows_of(corpus, ["prompt", "steer", "throttle", "brake", "prev_steer", "prev_throttle", "prev_brake"])
    differ = 0
    for row in rows:
        label = tuple(codec.rounded("control", row[k]) for k in ("steer", "throttle", "brake"))
        previous = codec.parse(row["prompt"]).previous
        if previous != label:
            differ += 1
            assert codec.controls(*label) not in row["prompt"]
    assert differ > 20  # frames where the expert changes its action show other numbers


def test_cruise_down_sampling_is_seeded_recorded_and_drops_only_cruising(dense, corpus, tmp_path):
    full = {r["sample_id"]: r for r in rows_of(corpus, ["sample_id", "facts"])}
    cruising = sum(1 for path in sorted((dense / "routes").glob("*.mcap"))
                   for frame in RouteLog(path).frames() if is_cruising(facts_of(frame)))
    assert cruising >= 5
    out = tmp_path / "half"
    assert main([str(dense), "--out", str(out), "--quiet", "--workers", "2", "--cruise-keep", "0.5"]) == 0
    info = open_corpus(out)
    kept = {r["sample_id"] for r in rows_of(out, ["sample_id"])}
    assert info.cruise_keep == 0.5 and info.cruise_dropped == len(full) - len(kept)
    assert 0 < info.cruise_dropped < cruising
    for sid in set(full) - kept:
        f = full[sid]["facts"]
        assert f["action"] == "keep" and f["cause"] == "lane"
    assert "cruise_keep 0.5" in (out / "README.md").read_text()
    again = tmp_path / "again"
    assert main([str(dense), "--out", str(again), "--quiet", "--workers", "1", "--cruise-keep", "0.5"]) == 0
    assert [s["sha256"] for s in open_corpus(again).shards] == [s["sha256"] for s in info.shards]
    assert main([str(dense), "--out", str(tmp_path / "bad"), "--cruise-keep", "0"]) == 2


def test_a_corpus_of_an_older_format_is_refused_naming_both_versions(corpus, tmp_path):
    import json
    import shutil

    from promptdrive.datasets.format import CorpusVersionError

    old = tmp_path / "old"
    shutil.copytree(corpus, old)
    info = json.loads((old / "info.json").read_text())
    for older in ("1.0", "2.1"):  # 2.1: task 1 only, the label column named uncertainty
        (old / "info.json").write_text(json.dumps(dict(info, version=older)))
        reads = re.escape(CORPUS_VERSION)
        with pytest.raises(CorpusVersionError, match=rf"corpus format {older}, this PromptDrive reads {reads}.*"
                                                     r"pd-describe"):
            open_corpus(old)
    (old / "info.json").write_text(json.dumps(dict(info, version="10.0")))
    with pytest.raises(CorpusVersionError, match="upgrade promptdrive"):  # versions compared as numbers
        open_corpus(old)


def test_weather_and_light_are_said(described):
    seen = {facts.weather for _, facts, _ in described}
    assert len(seen) >= 2
    for _, facts, text in described:
        assert any(w in text.target for w in ("daylight", "night", "sunset"))


def test_float32_numbers_round_the_way_the_columns_do():
    # A value whose float64 and float32 round differently at 2 decimals: the text follows the column.
    from promptdrive.descriptor.facts import f32

    value = 2.005
    assert round(value, 2) != round(float(np.float32(value)), 2)
    assert codec.number(f32(value), 2) == codec.number(float(np.float32(value)), 2)


def test_a_targets_perception_reads_back_as_its_facts(described):
    """read_scene, which scores an LM's perception sentence (pd-eval offline), gives back of every target what its
    facts hold: the light and its state, the stop sign, the lead vehicle, the nearest pedestrian, the junction."""
    from promptdrive.descriptor.language import read_scene
    from promptdrive.evaluator.offline import perception_scores

    seen = dict.fromkeys(("traffic_light", "stop_sign", "lead_vehicle", "pedestrian", "junction"), 0)
    for _, f, r in described:
        said = read_scene(r.target)
        light = None if f.traffic_light is None else (f.traffic_light, codec.rounded("distance",
                                                                                    f.traffic_light_distance))
        assert said["traffic_light"] == light, f.sample_id
        stop = None if f.stop_sign_distance is None else codec.rounded("distance", f.stop_sign_distance)
        assert said["stop_sign"] == stop, f.sample_id
        lead = next((o for o in f.objects if o.id == f.lead_id), None)
        assert said["lead_vehicle"] == (None if lead is None else codec.rounded("distance", lead.distance))
        walkers = [codec.rounded("distance", o.distance) for o in f.objects if o.cls == "pedestrian"]
        assert said["pedestrian"] == (min(walkers) if walkers else None), f.sample_id
        assert said["junction"] == (True if f.in_junction else None), f.sample_id
        for k, v in said.items():
            seen[k] += v is not None
    assert read_scene("Perception: stop sign in 2.7 m; lane 1 of 1; rain in daylight.")["stop_sign"] == 2.7
    # These towns have lights and no stop signs: every other kind is shown.
    assert seen["stop_sign"] == 0 and all(n > 0 for k, n in seen.items() if k != "stop_sign"), seen
    targets = [r.target for _, _, r in described]
    perfect = perception_scores([(t, t) for t in targets])
    assert all(m["precision"] == m["recall"] == 1.0 for k, m in perfect.items() if k != "stop_sign")
    assert all(m["distance_error_m"] in (0.0, None) for m in perfect.values())
    blind = perception_scores([("Perception: the road ahead is clear.", t) for t in targets])
    assert all(m["recall"] == 0.0 and m["precision"] is None for k, m in blind.items() if k != "stop_sign")
    # An answer that shifts every light by 2 m and calls it red: the distance error and the state say so.
    shifted = [(re.sub(r"(red|yellow|green) traffic light in (\d+\.\d) m",
                       lambda m: f"red traffic light in {float(m.group(2)) + 2:.1f} m", t), t) for t in targets]
    light = perception_scores(shifted)["traffic_light"]
    assert light["precision"] == light["recall"] == 1.0 and light["distance_error_m"] == pytest.approx(2.0, abs=1e-6)
    reds = sum(read_scene(t)["traffic_light"][0] == "red" for t in targets if read_scene(t)["traffic_light"])
    assert light["state_accuracy"] == pytest.approx(reds / light["both"], abs=1e-4)
