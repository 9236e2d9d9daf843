"""pd-eval on real SUMO routes: the expert scores what the collector scores, bad agents get the infractions and
failures they earn, a raising or hanging agent fails its route without stopping the run, a killed evaluation
resumes, the same seed gives the same results, and a trained driver drives from the sensors alone."""

import hashlib
import html
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from promptdrive.collector.expert import EXPERT_VERSION
from promptdrive.evaluator.benchmarks import BENCHMARKS, traffic_seed
from promptdrive.evaluator.pd_eval import main

SMOKE = BENCHMARKS["smoke"]


def results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def stable(data: dict) -> dict:
    """results.json without what a rerun may change: wall times and latencies (and the checksum over them), and the
    logs' hashes and sizes (a log names its run, the --out folder)."""
    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items() if k not in ("duration_system", "wall_time_s", "results_sha256",
                                                                   "log_sha256", "log_bytes") and "latency" not in k}
        if isinstance(v, list):
            return [clean(x) for x in v]
        return v

    return clean(data)


@pytest.fixture(scope="module")
def expert_eval(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "expert"
    assert main(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "2", "--out", str(out), "--quiet",
                 "--sensors", "none"]) == 0
    return out


def test_table_never_writes_over_an_evaluation_or_a_foreign_file(expert_eval, tmp_path, capsys):
    """pd-eval table DIR --csv DIR/results.json once replaced the evaluation with CSV (issue 24)."""
    before = (expert_eval / "results.json").read_bytes()
    assert main(["table", str(expert_eval), "--csv", str(expert_eval / "results.json")]) == 2
    assert "lies inside the evaluation" in capsys.readouterr().err
    assert main(["table", str(expert_eval), "--plots", str(expert_eval)]) == 2
    assert (expert_eval / "results.json").read_bytes() == before
    assert main(["table", str(expert_eval), "--csv", str(tmp_path / "t.csv")]) == 0
    assert main(["table", str(expert_eval), "--csv", str(tmp_path / "t.csv")]) == 0  # its own CSV: rewritten
    (tmp_path / "mine.csv").write_text("a,b\n1,2\n")
    assert main(["table", str(expert_eval), "--csv", str(tmp_path / "mine.csv")]) == 2
    assert (tmp_path / "mine.csv").read_text() == "a,b\n1,2\n"


@pytest.mark.parametrize("flags, named", [
    (["--agent-timeout", "nan"], "--agent-timeout"), (["--agent-timeout", "inf"], "--agent-timeout"),
    (["--seeds", str(10 ** 12)], "--seeds"), (["--limit", "4"], "--limit"),
    (["--agent", "driver", "--ckpt", "nowhere", "--sensors", "none"], "--sensors none"),
    (["--agent", "driver", "--ckpt", "nowhere", "--device", "gpu"], "--device 'gpu': not a torch device"),
    (["--agent", "eval_agents:InitRaises"], "constructing it raised RuntimeError: no weights here"),
])
def test_run_refuses_values_it_cannot_score_before_the_first_route(flags, named, tmp_path, capsys):
    """Once scored: every route 'crashed' (nan, inf, a driver without sensors) with DS 0 and exit 0 (issue 24)."""
    args = ["run", "--agent", "expert", "--bench", "smoke", "--out", str(tmp_path / "e"), "--quiet"]
    for i in range(0, len(flags), 2):  # the case's flags replace the defaults above
        if flags[i] in args:
            args[args.index(flags[i]) + 1] = flags[i + 1]
        else:
            args += flags[i:i + 2]
    assert main(args) == 2
    assert named in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_a_results_file_edited_or_damaged_is_refused_not_rescored(expert_eval, tmp_path, capsys):
    """One flipped digit in a score once printed "DS 106.7" with exit 0 (issue 24)."""
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(expert_eval, copy)
    data = json.loads((copy / "results.json").read_text())
    assert len(data["promptdrive"]["results_sha256"]) == 64
    data["_checkpoint"]["records"][0]["scores"]["score_composed"] = 106.7
    (copy / "results.json").write_text(json.dumps(data))
    assert main(["table", str(copy)]) == 2
    assert "does not match the checksum" in capsys.readouterr().err
    assert main(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "2", "--out", str(copy), "--quiet",
                 "--sensors", "none"]) == 2
    assert "does not match the checksum" in capsys.readouterr().err
    assert main(["table", str(expert_eval)]) == 0  # the original reads


def test_results_have_the_leaderboard_layout(expert_eval):
    data = results(expert_eval)
    cp = data["_checkpoint"]
    assert cp["progress"] == [6, 6] and data["entry_status"] == "Finished" and data["eligible"] is True
    assert len(data["labels"]) == len(data["values"])
    for r in cp["records"]:
        assert r["route_id"] == f"RouteScenario_{r['index']}_rep{r['seed']}"
        assert set(r["scores"]) == {"score_route", "score_penalty", "score_composed"}
        assert {"collisions_vehicle", "red_light", "route_dev", "vehicle_blocked"} <= set(r["infractions"])
        assert set(r["meta"]) == {"route_length", "duration_game", "duration_system"}
        assert (expert_eval / r["log"]).is_file()
    g = cp["global_record"]
    assert {"scores_mean", "scores_std_dev", "infractions", "meta", "per_town", "per_seed"} <= set(g)
    assert data["promptdrive"]["benchmark_checksum"] == SMOKE.checksum
    assert data["promptdrive"]["expert_version"] == EXPERT_VERSION  # which expert drove
    assert {r["seed"] for r in cp["records"]} == {0, 1}
    # Another seed, other traffic, the same route.
    assert len({r["traffic_seed"] for r in cp["records"]}) == 6


def test_the_expert_through_pd_eval_scores_what_the_collector_scores(expert_eval, sumo_backend, tmp_path):
    from promptdrive.collector.config import CollectConfig
    from promptdrive.collector.runner import run_route

    records = {r["route_id"]: r for r in results(expert_eval)["_checkpoint"]["records"]}
    route = SMOKE.routes[1]
    config = CollectConfig(routes=1, towns=[route.town], seed=1, sensors="none")
    row = run_route(sumo_backend, route, config, "direct", tmp_path / "r.mcap", traffic_seed=traffic_seed(route, 1))
    r = records[f"RouteScenario_{route.index}_rep1"]
    assert r["scores"] == {"score_route": row["route_completion"], "score_penalty": row["infraction_penalty"],
                           "score_composed": row["driving_score"]}
    assert r["meta"]["duration_game"] == row["sim_time_s"] and r["frames"] == row["frames"]
    assert results(expert_eval)["_checkpoint"]["global_record"]["scores_mean"]["score_composed"] >= 90


def test_the_same_seed_gives_the_same_results(expert_eval, tmp_path):
    again = tmp_path / "again"
    assert main(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "2", "--out", str(again), "--quiet",
                 "--sensors", "none", "--workers", "2"]) == 0
    assert stable(results(again)) == stable(results(expert_eval))


def test_bad_agents_get_the_infractions_and_failures_they_earn(tmp_path):
    out = tmp_path / "throttle"
    assert main(["run", "--agent", "eval_agents:FullThrottle", "--bench", "smoke", "--seeds", "1", "--out",
                 str(out), "--quiet", "--sensors", "none"]) == 0
    recs = results(out)["_checkpoint"]["records"]
    assert all(r["status"].startswith("Failed") for r in recs)
    assert all(r["infractions"]["route_dev"] or r["infractions"]["outside_route_lanes"]
               or r["infractions"]["collisions_layout"] or r["infractions"]["collisions_vehicle"] for r in recs)
    assert results(out)["_checkpoint"]["global_record"]["scores_mean"]["score_composed"] < 50
    out = tmp_path / "stops"
    assert main(["run", "--agent", "eval_agents:StopsForever", "--bench", "smoke", "--seeds", "1", "--limit", "1",
                 "--out", str(out), "--quiet", "--sensors", "none"]) == 0
    [r] = results(out)["_checkpoint"]["records"]
    assert r["status"] in ("Failed - Agent timed out", "Failed - Agent got blocked")
    assert r["scores"]["score_route"] < 5


@pytest.mark.parametrize("agent, status, needle", [
    ("eval_agents:Raises", "Failed - Agent crashed", "RuntimeError: the model fell over"),
    ("eval_agents:Hangs", "Failed - Agent took too long to respond", "longer than 1.0 s"),
    ("eval_agents:ReturnsNothing", "Failed - Agent crashed", "not NoneType"),
    ("eval_agents:NotANumber", "Failed - Agent crashed", "non-finite control (steer nan"),
    ("eval_agents:Exits", "Failed - Agent crashed", "SystemExit"),
])
def test_an_agent_that_raises_or_hangs_fails_its_route_and_the_run_goes_on(tmp_path, agent, status, needle):
    out = tmp_path / "bad"
    started = time.monotonic()
    assert main(["run", "--agent", agent, "--bench", "smoke", "--seeds", "1", "--limit", "2", "--out", str(out),
                 "--quiet", "--sensors", "none", "--agent-timeout", "1"]) == 0
    recs = results(out)["_checkpoint"]["records"]
    assert len(recs) == 2  # both routes ran
    for r in recs:
        assert r["status"] == status and needle in r["failure"], r["failure"]
        assert (out / r["log"]).is_file()  # the failed route's log is there to look at
    assert time.monotonic() - started < 120


def test_an_agent_sees_only_what_a_real_car_has(tmp_path):
    import eval_agents

    assert main(["run", "--agent", "eval_agents:Watcher", "--bench", "smoke", "--seeds", "1", "--limit", "1",
                 "--out", str(tmp_path / "w"), "--quiet", "--sensors", "all", "--agent-hz", "5"]) == 0
    w = eval_agents.Watcher.last
    assert len(w.plan.targets) == len(w.plan.commands) == len(w.plan.gps) >= 2
    assert "camera" in w.plan.calibration and "lidar" in w.plan.calibration
    times = [o.time for o in w.seen]
    assert times[1] - times[0] == pytest.approx(0.2)  # 5 Hz
    first = w.seen[0]
    assert first.camera_jpeg[:2] == b"\xff\xd8" and first.range_cm.shape == (32, 720)
    assert set(vars(first)) == {"time", "speed", "last_control", "command", "target_point", "gps", "compass",
                                "camera_jpeg", "range_cm"}
    assert any(o.last_control.throttle == pytest.approx(0.2) for o in w.seen[1:])  # it gets its own last control


def test_a_killed_evaluation_resumes_to_the_same_results(expert_eval, tmp_path):
    out = tmp_path / "killed"
    child = subprocess.Popen([sys.executable, "-c", "import sys; from promptdrive.evaluator.pd_eval import main; "
                              "sys.exit(main(sys.argv[1:]))", "run", "--agent", "expert", "--bench", "smoke",
                              "--seeds", "2", "--out", str(out), "--quiet", "--sensors", "none"])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (out / "results.json").is_file() and results(out)["_checkpoint"]["progress"][0] >= 2:
            break
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert results(out)["_checkpoint"]["progress"][0] < 6
    # Written by a version whose AgentSpec had fewer fields (and before results carried a checksum): the missing
    # fields take their defaults.
    old = results(out)
    del old["promptdrive"]["agent"]["templates"], old["promptdrive"]["results_sha256"]
    (out / "results.json").write_text(json.dumps(old))
    assert main(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "2", "--out", str(out), "--quiet",
                 "--sensors", "none"]) == 0
    assert stable(results(out)) == stable(results(expert_eval))
    # Another agent into the same folder is refused.
    assert main(["run", "--agent", "eval_agents:StopsForever", "--bench", "smoke", "--seeds", "2", "--out",
                 str(out), "--quiet", "--sensors", "none"]) == 2


def test_a_resume_drives_again_a_route_whose_log_was_cut(expert_eval, tmp_path, capsys):
    """A finished route's log cut since (a copy interrupted, a full disk elsewhere) once kept its record (issue 24)."""
    import shutil

    out = tmp_path / expert_eval.name  # the same name: a log names its run
    shutil.copytree(expert_eval, out)
    record = results(out)["_checkpoint"]["records"][0]
    log = out / record["log"]
    whole = log.read_bytes()
    assert record["log_sha256"] == hashlib.sha256(whole).hexdigest() and record["log_bytes"] == len(whole)
    log.write_bytes(whole[: len(whole) // 2])
    capsys.readouterr()
    assert main(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "2", "--out", str(out), "--quiet",
                 "--sensors", "none"]) == 0
    err = capsys.readouterr().err
    assert f"{record['route_id']}: {record['log']} is damaged" in err and "driven again" in err
    assert log.read_bytes() == whole  # driven again, to the same bytes
    assert stable(results(out)) == stable(results(expert_eval))


def test_table_prints_one_row_per_evaluation_and_saves_plots(expert_eval, tmp_path, capsys):
    assert main(["table", str(expert_eval), "--csv", str(tmp_path / "t.csv"), "--plots", str(tmp_path / "plots")]) == 0
    out = capsys.readouterr().out
    assert "| method | benchmark |" in out and f"| expert v{EXPERT_VERSION} | smoke v2 | 2 |" in out
    assert "| latency p50 / p95 [ms] | wall [min] |" in out and "| — |" in out  # the expert is not timed as an agent
    assert (tmp_path / "t.csv").read_text().startswith("method,benchmark,seeds,DS")
    for name in ("ds_per_town.png", "infractions.png"):
        png = (tmp_path / "plots" / name).read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 10_000


@pytest.mark.parametrize("argv, needle", [
    (["run", "--agent", "expert", "--bench", "nope"], "--bench 'nope': expected one of"),
    (["run", "--agent", "expert", "--seeds", "0"], "--seeds must be at least 1"),
    (["run", "--agent", "nope"], "--agent 'nope': expected expert, rule, rule+lights, rule+signs, expert-waypoints, "
                                 "planner, driver, driver+guard, lm, driver+lm or module:Class"),
    (["table", "garbled"], "results.json: unreadable"),
    (["table", "empty"], "results.json: not the results.json of pd-eval run"),
    (["table", "empty", "--csv", "x" * 250], "bytes is too long here"),
    (["offline", "--data", "nowhere", "--ckpt", "nowhere", "--max-rows", "-5"], "--max-rows must be 0"),
])
def test_bad_input_exits_2_and_names_it(tmp_path, capsys, argv, needle):
    (tmp_path / "garbled").mkdir()
    (tmp_path / "garbled" / "results.json").write_text("{not json")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "results.json").write_text("{}")
    argv = [str(tmp_path / a) if a in ("garbled", "empty") or a.startswith("xxx") else a for a in argv]
    assert main([*argv, *(["--out", str(tmp_path / "x"), "--quiet"] if argv[0] == "run" else [])]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err


def test_a_bug_is_not_reported_as_bad_input(tmp_path, monkeypatch, capsys):
    # Only a PromptDriveError is bad input: a plain ValueError from inside is a bug and keeps its traceback.
    from promptdrive.evaluator import run

    def broken_read_json_object(path):
        raise ValueError("a bug in reading the results")

    monkeypatch.setattr(run, "read_json_object", broken_read_json_object)
    with pytest.raises(ValueError, match="a bug in reading the results") as raised:
        main(["run", "--agent", "expert", "--bench", "smoke", "--out", str(tmp_path / "x"), "--quiet"])
    assert raised.traceback[-1].name == "broken_read_json_object"  # the frame that raised, not a re-raise
    assert "pd-eval: error" not in capsys.readouterr().err


def test_a_benchmarks_checksum_covers_its_scenario_rates(monkeypatch):
    from promptdrive.collector import scenarios

    before = BENCHMARKS["long"].checksum
    assert BENCHMARKS["long"].checksum == before  # stable
    monkeypatch.setitem(scenarios.DEFAULT_RATES, "cut_in", scenarios.DEFAULT_RATES["cut_in"] + 1.0)
    assert BENCHMARKS["long"].checksum != before  # "default" is the same word, the routes are not


def test_benchmark_routes_are_not_pd_collect_routes():
    from promptdrive.collector.config import CollectConfig, plan_routes

    collected = {s.seed for seed in range(3) for s in plan_routes(CollectConfig(routes=2000, seed=seed))}
    for bench in BENCHMARKS.values():
        assert not {r.seed for r in bench.routes} & collected
    long = BENCHMARKS["long"]
    assert all(r.length_m >= 1000 and r.density == "high" for r in long.routes)
    assert {r.town for r in long.routes} == set(__import__("promptdrive.collector.towns", fromlist=["towns_of"])
                                                .towns_of("sumo"))


def test_rule_lights_gives_up_a_lamp_that_stays_a_whole_cycle():
    """rule+lights stops for the lamp its camera shows (LAMP_STOP_SHORT before its line, however near), but not
    after standing LIGHT_GIVE_UP_S held by lamps (another road's red can stay in view), until it sees none."""
    from promptdrive.collector.agent import Observation, SparsePlan
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.rule_agents import LAMP_STOP_SHORT, LIGHT_GIVE_UP_S, STOP_GAP, RuleLightsAgent

    agent = RuleLightsAgent()
    agent.setup(SparsePlan(targets=[(100.0, 0.0)], gps=[(0.0, 0.0)], commands=["follow_lane"], calibration={},
                           route_length=100.0))
    clock = [0.0]

    def stop(gap, speed=0.0, dt=0.5):
        clock[0] += dt
        # the gap it stops STOP_GAP short of, as the line the finder gives
        agent.lamp_line = lambda obs: None if gap is None else gap - STOP_GAP + LAMP_STOP_SHORT
        return agent._lamp_stop(Observation(time=clock[0], speed=speed, last_control=Control(0.0, 0.0, 0.0),
                                            command="follow_lane", target_point=(50.0, 0.0), gps=(0.0, 0.0),
                                            compass=0.0))

    assert stop(12.0, speed=5.0) == 12.0 and stop(STOP_GAP - 0.5, speed=1.0) == STOP_GAP - 0.5
    held = 0
    while stop(STOP_GAP + 1.0) is not None and held < 1000:
        held += 1
    assert held == round(LIGHT_GIVE_UP_S / 0.5) - 1
    assert stop(STOP_GAP + 1.0) is None and stop(20.0, speed=3.0) is None  # given up while lamps stay in view
    assert stop(None) is None and stop(20.0, speed=3.0) == 20.0  # none seen: the next lamp holds again


def _camera_observation(actors, light_states=None, time=0.0, speed=0.0, weather="clear_noon"):
    """An Observation whose camera JPEG is the rig's real rendering of `actors` (world = ego frame) on flat
    asphalt, and the plan calibration that decodes it."""
    import cv2

    from promptdrive.collector.agent import Observation
    from promptdrive.collector.sensors.rig import JPEG_QUALITY, SensorRig, scene_boxes
    from promptdrive.collector.sensors.scene import ASPHALT, TownRaster
    from promptdrive.collector.sensors.weather import PRESETS
    from promptdrive.collector.world import Control, EgoState

    rig = SensorRig("camera")
    flat = TownRaster(np.full((800, 800, 3), ASPHALT, np.uint8), x0=-100.0, y_top=100.0, res=0.25)
    boxes = scene_boxes(actors, EgoState(0.0, 0.0, 0.0, 0.0), light_states or {})
    image = rig.camera.render(flat, 0.0, 0.0, 0.0, boxes, PRESETS[weather])
    jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1].tobytes()
    return Observation(time=time, speed=speed, last_control=Control(0.0, 0.0, 0.0), command="follow_lane",
                       target_point=(50.0, 0.0), gps=(0.0, 0.0), compass=0.0, camera_jpeg=jpeg), rig.calibration()


def _post(kind, x, y, yaw=0.0):
    from promptdrive.collector.world import Actor

    return Actor(f"{kind}:e", "static", x, y, yaw, 0.3, 0.3, 3.0, 0.0)


@pytest.mark.parametrize("weather", ["clear_noon", "rain"])
def test_the_lamp_finder_places_a_red_heads_line(weather):
    """rule+lights' lamp finder on the rendered camera: a red head on the kerb side gives the gap to its line (a
    metre past the pole); its green, and an empty road, give none."""
    from promptdrive.collector.agent import SparsePlan
    from promptdrive.evaluator.rule_agents import FRONT, RuleLightsAgent

    def line(actors, states):
        obs, calibration = _camera_observation(actors, light_states=states, weather=weather)
        agent = RuleLightsAgent()
        agent.setup(SparsePlan(targets=[(100.0, 0.0)], gps=[(0.0, 0.0)], commands=["follow_lane"],
                               calibration=calibration, route_length=100.0))
        return agent.lamp_line(obs)

    for ahead in (8.0, 15.0, 25.0):
        truth = ahead + 1.0 - FRONT
        assert line([_post("tl_pole", ahead, -3.5)], {"tl_pole:e": "r"}) == pytest.approx(truth, abs=0.5 + 0.08 * ahead)
        assert line([_post("tl_pole", ahead, -3.5)], {"tl_pole:e": "G"}) is None
    assert line([], {}) is None


@pytest.mark.parametrize("ahead", [6.0, 12.0, 20.0, 30.0])
def test_the_plate_finder_places_a_stop_line_from_the_camera(ahead):
    """rule+signs' plate finder reads the rendered camera: a plate facing the car on its kerb side gives the gap to
    its line (a metre past the post) within the pixel's resolution; a plate of a road crossing the car's, a red
    lamp above the horizon, a pedestrian below it and a plate on the far kerb give none."""
    from promptdrive.collector.agent import SparsePlan
    from promptdrive.collector.world import Actor
    from promptdrive.evaluator.rule_agents import FRONT, RuleSignsAgent

    def line(actors, **kw):
        obs, calibration = _camera_observation(actors, **kw)
        agent = RuleSignsAgent()
        agent.setup(SparsePlan(targets=[(100.0, 0.0)], gps=[(0.0, 0.0)], commands=["follow_lane"],
                               calibration=calibration, route_length=100.0))
        return agent.sign_line(obs)

    truth = ahead + 1.0 - FRONT  # the post stands a metre short of the line (collector/backends/sumo.py)
    seen = line([_post("stop_post", ahead, -3.5)])
    assert seen == pytest.approx(truth, abs=0.5 + 0.08 * ahead)
    assert line([_post("stop_post", ahead, -3.5, yaw=math.pi / 2)]) is None  # another road's, edge-on
    assert line([_post("stop_post", ahead, 3.5, yaw=math.pi)]) is None  # the opposite approach's, far kerb
    assert line([_post("tl_pole", ahead, -3.5)], light_states={"tl_pole:e": "r"}) is None  # a lamp, not a plate
    walker = Actor("p", "pedestrian", ahead, -2.0, 0.0, 0.5, 0.5, 1.8, 0.0)
    assert line([walker]) is None


def test_rule_signs_stands_at_the_line_then_goes_on():
    """rule+signs holds for a plate's line, remembers it when the plate leaves the view beside the bumper, stands
    STOP_SIGN_WAIT close to it, then no plate holds it for SIGN_GONE_M of driving."""
    from promptdrive.collector.agent import Observation, SparsePlan
    from promptdrive.collector.expert import STOP_SIGN_WAIT
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.rule_agents import SIGN_GONE_M, SIGN_STOP_SHORT, STOP_GAP, RuleSignsAgent

    agent = RuleSignsAgent()
    agent.setup(SparsePlan(targets=[(100.0, 0.0)], gps=[(0.0, 0.0)], commands=["follow_lane"], calibration={},
                           route_length=100.0))
    clock = [0.0]

    def stop(line, speed, dt=0.5):
        clock[0] += dt
        agent.sign_line = lambda obs: line
        return agent._sign_stop(Observation(time=clock[0], speed=speed, last_control=Control(0.0, 0.0, 0.0),
                                            command="follow_lane", target_point=(50.0, 0.0), gps=(0.0, 0.0),
                                            compass=0.0))

    assert stop(20.0, speed=4.0) == pytest.approx(20.0 - SIGN_STOP_SHORT + STOP_GAP)
    assert stop(None, speed=4.0) == pytest.approx(18.0 - SIGN_STOP_SHORT + STOP_GAP)  # remembered: 2 m driven
    agent.odometer.distance += 18.0 - SIGN_STOP_SHORT  # it drove up to the line
    held = 0
    while stop(None, speed=0.0) is not None and held < 100:
        held += 1
    assert held == round(STOP_SIGN_WAIT / 0.5) - 1
    assert stop(5.0, speed=2.0) is None  # stopped at it: the next plate seen soon after does not hold
    agent.odometer.distance += SIGN_GONE_M
    assert stop(5.0, speed=2.0) == pytest.approx(5.0 - SIGN_STOP_SHORT + STOP_GAP)


def test_the_guard_stops_at_the_lines_the_drivers_head_sees():
    """driver+guard's lines: a light's line where the head puts it, remembered along the distance driven when the
    head loses it, held until the camera shows no red lamp while the car stands (not when the stop would be harsher
    than the expert's emergency bound); a stop sign's until the car has stood in its zone, once per sign, re-armed
    when the head has not seen one for a while; the lamp and plate finders' lines where the head sees none."""
    import torch

    from eval_agents import GuardedBlindPlan
    from promptdrive.collector.agent import Observation, SparsePlan
    from promptdrive.collector.expert import COMFORT_DECEL, STOP_LINE_MARGIN, STOP_SIGN_WAIT
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.agents import LAMP_CLEAR_S, LINE_ERROR_M, LINE_REARM_S
    from promptdrive.evaluator.rule_agents import LAMP_STOP_SHORT, LIGHT_GIVE_UP_S
    from promptdrive.trainer.data import AFFORDANCE_REACH_M

    agent = GuardedBlindPlan()
    plan = SparsePlan(targets=[(100.0, 0.0)], gps=[(0.0, 0.0)], commands=["follow_lane"], calibration={},
                      route_length=100.0)
    agent.setup(plan)
    clock = [0.0]

    def limits(dt, speed, light=None, sign=None):
        clock[0] += dt
        logits = torch.tensor([[4.0 if light is not None else -4.0, 4.0 if sign is not None else -4.0, -4.0]])
        shares = torch.tensor([[(light or 0.0) / AFFORDANCE_REACH_M[0], (sign or 0.0) / AFFORDANCE_REACH_M[1]]])
        agent.outputs = {"affordance_logits": logits, "affordance_distances": shares}
        return [(round(v, 3), r, round(g, 3)) for v, r, g in agent._line_limits(
            Observation(time=clock[0], speed=speed, last_control=Control(0.0, 0.0, 0.0), command="follow_lane",
                        target_point=(50.0, 0.0), gps=(0.0, 0.0), compass=0.0))]

    def at_line(left):
        return round((2 * COMFORT_DECEL * (left - STOP_LINE_MARGIN - LINE_ERROR_M)) ** 0.5, 3)

    assert limits(0.0, 6.0) == []
    # A light is stood LAMP_STOP_SHORT short of its line, where the lamp stays in the camera's view.
    short = LAMP_STOP_SHORT
    assert limits(0.1, 6.0, light=21.0) == [(at_line(21.0 - short), "light", round(21.0 - short, 3))]
    # the head lost it: 3 m nearer, still held
    assert limits(0.5, 6.0) == [(at_line(18.0 - short), "light", round(18.0 - short, 3))]
    # Standing at the line with a red lamp in the camera (the rule+lights floor's finder, given here), it holds;
    # with none for LAMP_CLEAR_S it goes, and the head's "light" at the line does not hold it again.
    agent.floor.lamp_line = lambda obs: 5.0
    for _ in range(20):
        assert [r for _, r, _ in limits(0.1, 0.0, light=1.0)] == ["light"]
    agent.floor.lamp_line = lambda obs: None
    steps = 0
    while limits(0.1, 0.0, light=1.0) and steps < 100:
        steps += 1
    assert steps == round(LAMP_CLEAR_S / 0.1) - 1
    assert limits(0.1, 2.0, light=1.0) == []
    assert limits(LINE_REARM_S + 0.1, 6.0) == []
    assert limits(0.1, 8.0, light=4.0) == [] and limits(0.1, 8.0, light=3.2) == []  # too late to stop: it goes
    # A stop sign, lost by the head close to it: held by where it was, until the car has stood in its zone.
    assert limits(LINE_REARM_S + 0.1, 3.0, sign=10.0) == [(at_line(10.0), "stop_sign", 10.0)]
    assert limits(1.0, 3.0) == [(at_line(7.0), "stop_sign", 7.0)]
    assert limits(1.0, 3.0) == [(at_line(4.0), "stop_sign", 4.0)]  # in its zone, still rolling
    stood = 0.0
    while limits(0.1, 0.0) and stood < 10.0:
        stood += 0.1
    assert stood == pytest.approx(STOP_SIGN_WAIT - 0.1, abs=0.01)
    assert limits(0.1, 2.0, sign=1.0) == []  # stood: it goes, though the head still sees the sign
    assert limits(LINE_REARM_S + 0.1, 6.0) == []
    assert [r for _, r, _ in limits(0.1, 6.0, sign=15.0)] == ["stop_sign"]  # the next sign holds again
    # A lamp the head does not see: a light line where the floor stands for it, LAMP_STOP_SHORT before its line.
    agent.setup_guard(plan)
    agent.floor.lamp_line = lambda obs: 20.0 + LAMP_STOP_SHORT
    assert limits(0.1, 6.0) == [(at_line(20.0), "light", 20.0)]
    # the head's distance where it sees one
    assert limits(0.1, 6.0, light=18.0) == [(at_line(18.0 - short), "light", round(18.0 - short, 3))]
    # Standing at it, the line holds while the lamp stays, up to a whole signal cycle (another road's red can stay).
    held = 0
    while limits(0.5, 0.0) and held < 1000:
        held += 1
    assert held == round(LIGHT_GIVE_UP_S / 0.5) - 1
    agent.setup_guard(plan)
    agent.floor.lamp_line = lambda obs: -0.4  # its line behind the bumper: passed, not for it
    assert limits(0.1, 0.0) == []
    agent.setup_guard(plan)
    agent.floor.lamp_line = lambda obs: 1.0  # creeping nearer than the floor stands: it stops where it is
    assert limits(0.1, 0.5) == [(0.0, "light", round(1.0 - LAMP_STOP_SHORT, 3))]
    agent.floor.lamp_line = lambda obs: None
    # A stop plate the head does not see (the rule+signs finder's gap is to the line): a stop-sign line there,
    # stood at once; one behind the bumper is passed.
    agent.setup_guard(plan)
    agent.floor.sign_line = lambda obs: 12.0
    assert limits(0.1, 5.0) == [(at_line(12.0), "stop_sign", 12.0)]
    agent.floor.sign_line = lambda obs: 1.0
    stood = 0.0
    while limits(0.1, 0.0) and stood < 10.0:
        stood += 0.1
    assert stood == pytest.approx(STOP_SIGN_WAIT - 0.1, abs=0.01)
    assert limits(0.1, 2.0) == []  # stood: it goes, though the plate is still in view
    agent.setup_guard(plan)
    agent.floor.sign_line = lambda obs: -0.5
    assert limits(0.1, 3.0) == []
    agent.floor.sign_line = lambda obs: None
    agent.outputs = {}  # a driver without an affordance head: only the lamp finder's lines
    assert agent._line_limits(Observation(time=clock[0] + 5.0, speed=6.0, last_control=Control(0.0, 0.0, 0.0),
                                          command="follow_lane", target_point=(50.0, 0.0), gps=(0.0, 0.0),
                                          compass=0.0)) == []


def test_a_driver_that_stood_its_stop_at_a_sign_goes_on_for_a_while():
    """A target-speed head cannot tell a stop sign's wait from its end in one frame: once the car has stood
    STOP_SIGN_WAIT where the cause head blames a sign, a hold blamed on the sign is not taken for STOP_SIGN_GO_M;
    one blamed on anything else stands."""
    import torch

    from promptdrive.collector.agent import Observation
    from promptdrive.collector.expert import STOP_SIGN_WAIT
    from promptdrive.collector.world import Control
    from promptdrive.common.definitions import Odometer
    from promptdrive.evaluator.agents import STOP_SIGN_GO_M, DriverAgent
    from promptdrive.trainer.data import AFFORDANCE_CAUSES

    agent = DriverAgent.__new__(DriverAgent)  # its stop-sign memory alone, without a model
    agent.odometer, agent.go_from = Odometer(), None

    def go_on(time, speed, stood, cause="stop_sign"):
        logits = torch.full((1, len(AFFORDANCE_CAUSES)), -5.0)
        logits[0, AFFORDANCE_CAUSES.index(cause)] = 5.0
        agent.outputs = {"cause_logits": logits}
        return agent._past_stop_sign(Observation(time=time, speed=speed, last_control=Control(0.0, 0.0, 0.0),
                                                 command="follow_lane", target_point=(50.0, 0.0), gps=(0.0, 0.0),
                                                 compass=0.0), stood)

    assert not go_on(0.0, 0.0, 0.5 * STOP_SIGN_WAIT)
    assert not go_on(0.1, 0.0, STOP_SIGN_WAIT, cause="red_light")  # a red light's hold stands, however long
    assert go_on(0.2, 0.0, STOP_SIGN_WAIT)
    assert not go_on(0.3, 0.0, STOP_SIGN_WAIT, cause="follow")  # a lead ahead holds it meanwhile
    time = 0.3
    while agent.odometer.distance < STOP_SIGN_GO_M - 0.5:  # driving off at 2 m/s past the sign the head still sees
        time += 0.1
        assert go_on(time, 2.0, 0.0)
    for _ in range(5):
        time += 0.1
        go_on(time, 2.0, 0.0)
    assert not go_on(time + 0.1, 2.0, 0.0)  # STOP_SIGN_GO_M on: the next sign holds it again
    agent.outputs = {}
    assert not agent._past_stop_sign(Observation(time=time + 1, speed=0.0, last_control=Control(0.0, 0.0, 0.0),
                                                 command="follow_lane", target_point=(50.0, 0.0), gps=(0.0, 0.0),
                                                 compass=0.0), 5.0)  # no cause head: nothing to release


@pytest.mark.slow
def test_the_guard_slows_a_plan_that_brakes_for_nothing_where_the_lidar_sees_something(tmp_path):
    """driver+guard's layer (the `rule` floor's LiDAR brake) under a plan blind to what is ahead, on grid-v1's
    queue at a red light: where the corridor holds a return, the driven plan is the proposed one capped at the
    floor's speed for that gap, along the same path, and the car stops behind what it saw."""
    from mcap.reader import make_reader

    from promptdrive.collector.expert import COMFORT_DECEL, STOP_LINE_MARGIN
    from promptdrive.common.controller import capped_plan
    from promptdrive.evaluator.agents import LINE_ERROR_M
    from promptdrive.evaluator.rule_agents import speed_at_gap

    out = tmp_path / "guard"
    assert main(["run", "--agent", "eval_agents:GuardedBlindPlan", "--bench", "smoke", "--seeds", "1", "--limit",
                 "2", "--out", str(out), "--quiet", "--agent-hz", "5"]) == 0
    records = results(out)["_checkpoint"]["records"]
    guarded = []
    for r in records:
        with open(out / r["log"], "rb") as f:
            outputs = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/agent/output"])]
        guarded += [o for o in outputs if o["guard_gap_m"] is not None]
        assert all(not o["proposal_waypoints"] for o in outputs if o["guard_gap_m"] is None)
    # A plan without heads sees no sign; its light lines are the lamp finder's (the smoke routes have lights).
    assert guarded and "lidar" in {o["guard_reason"] for o in guarded} <= {"lidar", "light", "stop_sign"}
    for o in guarded:  # the proposal is the plan the guard replaced
        allowed = (speed_at_gap(o["guard_gap_m"]) if o["guard_reason"] == "lidar" else
                   (2 * COMFORT_DECEL * max(o["guard_gap_m"] - STOP_LINE_MARGIN - LINE_ERROR_M, 0.0)) ** 0.5)
        assert o["guard_speed"] == pytest.approx(allowed, abs=0.01)
        assert np.allclose(o["waypoints"], capped_plan(o["proposal_waypoints"], o["guard_speed"]), atol=0.01)
    assert any(not np.allclose(o["waypoints"], o["proposal_waypoints"]) for o in guarded)  # it did slow the plan
    assert any(o["brake"] > 0.5 and o["guard_gap_m"] < 6.0 for o in guarded)  # and stopped behind what it saw
    assert main(["run", "--agent", "driver+guard", "--bench", "smoke", "--out", str(tmp_path / "x")]) == 2


@pytest.mark.slow
def test_a_trained_driver_drives_from_the_sensors(tiny_corpus, tiny_driver, tmp_path):
    corpus, ck = tiny_corpus / "corpus", tiny_driver
    out = tmp_path / "driver"
    assert main(["run", "--agent", "driver", "--ckpt", str(ck), "--bench", "smoke", "--seeds", "1",
                 "--limit", "1", "--out", str(out), "--quiet", "--agent-hz", "5"]) == 0
    [r] = results(out)["_checkpoint"]["records"]
    assert r["agent_calls"] > 10 and r["agent_latency_p50_ms"] > 0
    from promptdrive.collector.reader import RouteLog
    from mcap.reader import make_reader

    with open(out / r["log"], "rb") as f:
        outputs = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/agent/output"])]
    assert outputs and all(len(o["waypoints"]) == 4 for o in outputs[1:])
    assert RouteLog(out / r["log"]).summary is not None
    assert main(["run", "--agent", "driver", "--bench", "smoke", "--out", str(tmp_path / "x")]) == 2  # no --ckpt
    # Open loop on the corpus it was trained on, beside the trivial baselines.
    assert main(["offline", "--data", str(corpus), "--ckpt", str(ck), "--split", "train",
                 "--json", str(tmp_path / "offline.json")]) == 0
    metrics = json.loads((tmp_path / "offline.json").read_text())
    assert {"driver", "cv_straight", "cv_route", "cv_target", "stop"} == set(metrics["methods"])
    assert metrics["rows"] > 50 and metrics["methods"]["stop"]["fde"] > metrics["methods"]["cv_route"]["fde"]
    assert set(metrics["methods"]["driver"]["l2_per_horizon"]) == {"0.5s", "1.0s", "1.5s", "2.0s"}
    # The stops: every stopped frame of the split, by what the expert does there.
    import pyarrow.compute as pc
    import pyarrow.dataset as ds

    frames = ds.dataset(corpus / "data").to_table(columns=["split", "task", "speed", "throttle", "brake"])
    stopped = frames.filter(pc.and_(pc.and_(pc.equal(frames["split"], "train"), pc.equal(frames["task"], 1)),
                                    pc.less(frames["speed"], 0.3)))
    drive_off = pc.sum(pc.greater(stopped["throttle"], stopped["brake"])).as_py()
    stops = metrics["stops"]
    assert (stops["drive_off"]["frames"], stops["hold"]["frames"]) == (drive_off, stopped.num_rows - drive_off)
    assert drive_off >= 1  # a route's first frame at least
    assert all(0 <= d["model_drives_off"] <= d["frames"] for d in stops.values())
    assert main(["offline", "--data", str(tmp_path / "nowhere"), "--ckpt", str(ck)]) == 2
    # --json replaces only a file it wrote: never an input's file, nor another file (issue 24).
    assert main(["offline", "--data", str(corpus), "--ckpt", str(ck), "--split", "train",
                 "--json", str(tmp_path / "offline.json")]) == 0  # its own file: rewritten
    info = (corpus / "info.json").read_bytes()
    for target in (corpus / "info.json", Path(ck) / "state.json"):
        before = target.read_bytes() if target.is_file() else None
        assert main(["offline", "--data", str(corpus), "--ckpt", str(ck), "--json", str(target)]) == 2
        assert (target.read_bytes() if target.is_file() else None) == before
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}\n')
    assert main(["offline", "--data", str(corpus), "--ckpt", str(ck), "--json", str(notes)]) == 2
    assert notes.read_text() == '{"mine": 1}\n' and (corpus / "info.json").read_bytes() == info


@pytest.fixture(scope="module")
def tiny_lm(tiny_corpus):
    """A pd-train lm checkpoint (`ck/`) trained a few steps beside the tiny corpus (`run/`, `corpus/`)."""
    pytest.importorskip("torch")
    from promptdrive.trainer.pd_train import main as train

    assert train(["lm", "--data", str(tiny_corpus / "corpus"), "--out", str(tiny_corpus / "ck"), "--steps", "3",
                  "--quiet", "--workers", "0"]) == 0
    return tiny_corpus


def test_an_lm_evaluations_model_content_covers_its_templates(tiny_lm, tmp_path):
    """A resume checks agent_content: for an LM it changes with its checkpoint and with the templates it renders."""
    import shutil

    from promptdrive.descriptor.render import DEFAULT_DIR
    from promptdrive.evaluator.agents import AgentSpec, model_digest

    folder = tmp_path / "prompts"
    shutil.copytree(DEFAULT_DIR, folder, ignore=shutil.ignore_patterns("samples", "__pycache__", "*.py"))
    spec = AgentSpec("lm", str(tiny_lm / "ck"), templates=str(folder))
    before = model_digest(spec)
    assert before == model_digest(AgentSpec("lm", str(tiny_lm / "ck")))  # the same templates as the shipped ones
    (folder / "prompt.j2").write_text((folder / "prompt.j2").read_text() + "{# edited #}\n")
    assert model_digest(spec) != before


def test_an_lm_checkpoint_with_a_cut_tokenizer_is_refused_by_name(tiny_lm, tmp_path, capsys):
    import shutil

    ck = tmp_path / "ck"
    shutil.copytree(tiny_lm / "ck", ck)
    tokenizer = ck / "tokenizer.json"
    tokenizer.write_bytes(tokenizer.read_bytes()[:200])
    capsys.readouterr()
    assert main(["offline", "--data", str(tiny_lm / "corpus"), "--ckpt", str(ck), "--max-rows", "1"]) == 2
    err = capsys.readouterr().err
    assert "tokenizer.json: missing or not a readable tokenizer" in err and "Traceback" not in err, err


@pytest.mark.slow
def test_the_lm_agent_drives_from_the_corpus_prompt_and_brakes_on_an_unreadable_answer(tiny_lm, tmp_path):
    out = tmp_path / "lm"
    assert main(["run", "--agent", "lm", "--ckpt", str(tiny_lm / "ck"), "--bench", "smoke", "--seeds", "1",
                 "--limit", "1", "--out", str(out), "--quiet", "--agent-hz", "0.2"]) == 0
    [r] = results(out)["_checkpoint"]["records"]
    assert r["agent_calls"] > 3 and 0 <= r["parse_failures"] <= r["agent_calls"] and r["agent_latency_p95_ms"] > 0
    from mcap.reader import make_reader

    with open(out / r["log"], "rb") as f:
        outputs = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages(topics=["/agent/output"])]
    assert outputs and all(isinstance(o["text"], str) for o in outputs[1:])
    # Frames log the answer in force (the agent answers at 0.2 Hz, frames are 2 Hz): an unreadable one braked.
    unreadable = [o for o in outputs if o["parse_failed"]]
    assert bool(unreadable) == (r["parse_failures"] > 0)
    assert all(o["brake"] == 1.0 and o["throttle"] == 0.0 for o in unreadable)
    # The report lists its answers where the text changes, as the log holds them.
    assert main(["report", str(out), "--out", str(tmp_path / "report"), "--quiet"]) == 0
    page = (tmp_path / "report" / "routes" / "lm" / f"{r['route_id']}.html").read_text()
    assert '<table id="answers">' in page
    first = next(o["text"] for o in outputs if o["text"])
    assert html.escape(first, quote=True) in page
    assert main(["run", "--agent", "lm", "--bench", "smoke", "--out", str(tmp_path / "x")]) == 2  # no --ckpt
    # Open loop: its answers to the corpus's own prompts, read by the codec.
    assert main(["offline", "--data", str(tiny_lm / "corpus"), "--ckpt", str(tiny_lm / "ck"), "--split", "train",
                 "--max-rows", "8", "--json", str(tmp_path / "lm.json")]) == 0
    m = json.loads((tmp_path / "lm.json").read_text())
    assert m["rows"] == 8 and 0.0 <= m["parse_rate"] <= 1.0 and len(m["examples"]) == 3
    assert set(m["field_read_rate"]) == {"waypoints", "steer", "throttle", "brake"}
    assert all(e["target"].count("waypoints") >= 1 for e in m["examples"])  # the targets they are compared with
    assert m["stops"]["drive_off"]["frames"] >= 1
    # Its perception sentences scored against the targets', per kind.
    assert set(m["perception"]) == {"traffic_light", "stop_sign", "lead_vehicle", "pedestrian", "junction"}
    for kind in m["perception"].values():
        assert kind["both"] <= min(kind["said"], kind["present"]) and kind["present"] <= m["rows"]
        assert all(v is None or 0.0 <= v <= 1.0 for v in (kind["precision"], kind["recall"]))


def test_a_rows_joint_tokens_do_not_depend_on_its_batch(tiny_lm):
    """pd-eval offline encodes a whole batch and keeps the rows it asks about (the LiDAR pillars are concatenated
    over a batch's rows, so cutting rows out before the encoder would mix them): a row's tokens in a batch are its
    tokens alone."""
    import torch

    from promptdrive.evaluator.lm_agent import LMAgent
    from promptdrive.trainer.data import LM_COLUMNS, CorpusStream

    agent = LMAgent(str(tiny_lm / "ck"), renders=False)

    def batches(size):
        return CorpusStream(tiny_lm / "corpus", "train", LM_COLUMNS, size, 0, 0.0, agent.preset.encoder.lidar_input,
                            infinite=False, workers=0)

    with torch.no_grad():
        together = agent.model.encoder(next(iter(batches(4))))
        alone = [agent.model.encoder(b) for b, _ in zip(batches(1), range(4))]
    assert agent.preset.encoder.lidar_input == "pillars"
    for k in range(4):
        torch.testing.assert_close(together[k], alone[k][0], rtol=1e-4, atol=1e-5)


def test_lm_offline_counts_where_the_lm_drives_off_from_a_stop(tiny_lm, monkeypatch):
    """Its own controls decide: an LM that always accelerates drives off at every stop, one that always brakes
    (or answers unreadably, which brakes) at none; each kind is capped at stop_rows frames."""
    from promptdrive.descriptor.codec import NumberCodec
    from promptdrive.evaluator.offline import lm_offline_metrics
    from promptdrive.trainer.lm import TextTokenizer

    import pyarrow.compute as pc
    import pyarrow.dataset as ds

    t = ds.dataset(tiny_lm / "corpus" / "data").to_table(columns=["split", "task", "speed", "throttle", "brake"])
    t = t.filter(pc.and_(pc.and_(pc.equal(t["split"], "train"), pc.equal(t["task"], 1)), pc.less(t["speed"], 0.3)))
    drive_off = pc.sum(pc.greater(t["throttle"], t["brake"])).as_py()
    available = {"drive_off": drive_off, "hold": t.num_rows - drive_off}
    assert available["hold"] >= 2  # consecutive held frames (the goal's), so one batch holds more than the cap
    codec = NumberCodec()
    go = f"Action: {codec.waypoints([(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (4.0, 0.0)])}; {codec.controls(0, 0.7, 0)}."
    stay = f"Action: {codec.waypoints([(0.0, 0.0)] * 4)}; {codec.controls(0, 0, 1)}."
    counts = {}
    for name, text in (("go", go), ("stay", stay), ("unreadable", "I see a car.")):
        monkeypatch.setattr(TextTokenizer, "decode", lambda self, ids, text=text: text)
        counts[name] = lm_offline_metrics(str(tiny_lm / "ck"), tiny_lm / "corpus", "train", max_rows=1,
                                          stop_rows=1, batch_size=16)["stops"]
    for kind, d in counts["go"].items():
        assert d["frames"] == min(1, available[kind]) and d["model_drives_off"] == d["frames"]
        assert counts["stay"][kind] == counts["unreadable"][kind] == {**d, "model_drives_off": 0,
                                                                      "share": 0.0 if d["frames"] else None}
    assert counts["go"]["drive_off"]["frames"] >= 1


def test_the_requery_rule(tiny_lm, monkeypatch):
    """The answer's controls are checked against the PID's of its own waypoints: agreeing, they drive; disagreeing,
    the LM is asked once more; still disagreeing, the waypoints lead; unreadable, the car brakes."""
    from promptdrive.collector.agent import Observation
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.lm_agent import LMAgent

    agent = LMAgent(str(tiny_lm / "ck"))
    codec = agent.codec
    _, jpeg, range_cm = next(RouteLog(sorted((tiny_lm / "run" / "routes").glob("*.mcap"))[0]).sensor_frames())
    obs = Observation(1.0, 0.0, Control(0.0, 0.0, 1.0), "follow_lane", (20.0, 0.0), (0.0, 0.0), 0.0, jpeg, range_cm)
    stop = [(0.0, 0.0)] * 4  # waypoints that stand still: the PID brakes fully, steers 0

    def answers(*texts):
        queue = list(texts)
        monkeypatch.setattr(agent, "_answer", lambda joint, system, prompt: queue.pop(0))

    def say(steer, throttle, brake):
        return f"Action: {codec.waypoints(stop)}; {codec.controls(steer, throttle, brake)}."

    answers(say(0.0, 0.0, 1.0))
    first = agent.act(obs)
    assert first.requeries == 0 and first.control.brake == 1.0 and not first.parse_failed
    answers(say(0.0, 0.7, 0.0), say(0.05, 0.0, 0.85))  # contradicts its waypoints, then agrees (Σ|Δ| 0.2)
    fixed = agent.act(obs)
    assert fixed.requeries == 1 and (fixed.control.steer, fixed.control.brake) == (0.05, 0.85)
    answers(say(0.0, 0.0, 0.65), say(0.0, 0.0, 1.0))  # Σ|Δ| 0.35: over the trigger
    assert agent.act(obs).requeries == 1
    answers(say(0.0, 0.7, 0.0), say(0.0, 0.7, 0.0))  # contradicts twice: the waypoints lead
    led = agent.act(obs)
    assert led.requeries == 1 and led.control.throttle == 0.0 and led.control.brake == 1.0
    answers("I see a car ahead.")
    unreadable = agent.act(obs)
    assert unreadable.parse_failed and unreadable.control == Control(0.0, 0.0, 1.0)


def test_the_lm_agent_renders_the_templates_it_was_trained_on(tiny_lm, tiny_driver, tmp_path, capsys):
    """The checkpoint records its corpus's templates; an agent rendering another prompt.j2 is refused, naming the
    flag and the file; a copy of the same folder is accepted; the flag is refused for an agent that renders none."""
    import shutil

    from promptdrive.descriptor.render import DEFAULT_DIR
    from promptdrive.evaluator.agents import AgentProblem
    from promptdrive.evaluator.lm_agent import LMAgent
    from promptdrive.trainer import checkpoint

    state = checkpoint.read_state(checkpoint.latest(tiny_lm / "ck"))
    corpus = json.loads((tiny_lm / "corpus" / "info.json").read_text())
    assert state["templates"] == corpus["templates"] and state["templates"]["prompt"]["sha256"]
    same = tmp_path / "same"
    shutil.copytree(DEFAULT_DIR, same)
    assert LMAgent(str(tiny_lm / "ck"), templates=same).renderer.templates["prompt"].path.parent == same
    edited = tmp_path / "edited"
    shutil.copytree(DEFAULT_DIR, edited)
    prompt = edited / "prompt.j2"
    prompt.write_text(prompt.read_text().replace("Command:", "Order:"))
    with pytest.raises(AgentProblem, match=r"--templates .*edited: prompt\.j2 is not the template the LM was trained"):
        LMAgent(str(tiny_lm / "ck"), templates=edited)
    assert main(["run", "--agent", "lm", "--ckpt", str(tiny_lm / "ck"), "--templates", str(edited), "--bench",
                 "smoke", "--limit", "1", "--seeds", "1", "--out", str(tmp_path / "e"), "--quiet"]) == 2
    assert "prompt.j2 is not the template" in capsys.readouterr().err and not (tmp_path / "e").exists()
    assert main(["run", "--agent", "expert", "--templates", str(same), "--bench", "smoke", "--limit", "1",
                 "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "only the lm and driver+lm agents render prompts" in capsys.readouterr().err
    # The correction prompt is driver+lm's alone: the lm agent never renders it.
    from promptdrive.evaluator.lm_agent import DriverLMAgent

    other_correction = tmp_path / "correction"
    shutil.copytree(DEFAULT_DIR, other_correction)
    correction = other_correction / "correction.j2"
    correction.write_text(correction.read_text() + " ")
    LMAgent(str(tiny_lm / "ck"), templates=other_correction)
    with pytest.raises(AgentProblem, match=r"correction\.j2 is not the template"):
        DriverLMAgent(str(tiny_driver), str(tiny_lm / "ck"), templates=other_correction)
    with pytest.raises(AgentProblem, match=r"--templates .*nowhere: .*system\.j2: missing"):
        LMAgent(str(tiny_lm / "ck"), templates=tmp_path / "nowhere")


def test_driver_plus_lm_asks_the_lm_only_where_the_driver_is_uncertain(tiny_lm, tiny_driver, monkeypatch):
    """The LM gets the driver's proposal in the task-3 prompt; its readable answer drives (under the agreement
    rule), an unreadable one leaves the driver's control; below the threshold the LM is not asked."""
    import copy

    from promptdrive.collector.agent import Observation
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.lm_agent import DriverLMAgent

    agent = DriverLMAgent(str(tiny_driver), str(tiny_lm / "ck"), threshold=0.0)
    codec = agent.lm.codec
    _, jpeg, range_cm = next(RouteLog(sorted((tiny_lm / "run" / "routes").glob("*.mcap"))[0]).sensor_frames())
    obs = Observation(1.0, 3.0, Control(0.0, 0.3, 0.0), "follow_lane", (20.0, 0.0), (0.0, 0.0), 0.0, jpeg, range_cm)
    prompts = []

    def answer(text):
        monkeypatch.setattr(agent.lm, "_answer", lambda joint, system, prompt: prompts.append(prompt) or text)

    waypoints, own, _ = agent.driver.predict(obs)
    stop = [(0.0, 0.0)] * 4
    answer(f"Correction: it accelerates where I should be braking. Action: {codec.waypoints(stop)}; "
           f"{codec.controls(0.0, 0.0, 1.0)}.")
    out = agent.act(obs)
    assert out.uncertainty_triggered and out.control == Control(0.0, 0.0, 1.0) and not out.parse_failed
    # The task-3 prompt holds the driver's proposal as the corpus writes it.
    assert "driving model" in prompts[-1].lower() and codec.waypoints(waypoints) in prompts[-1]
    assert codec.controls(own.steer, own.throttle, own.brake) in prompts[-1]
    answer("no idea")
    pid = copy.deepcopy(agent.driver.controller)  # the PID keeps state: what it would answer now
    out = agent.act(obs)
    assert out.uncertainty_triggered and out.parse_failed and out.control == Control(*pid.control(waypoints, obs.speed))
    agent.threshold = 1.01  # never uncertain enough
    calls = len(prompts)
    pid = copy.deepcopy(agent.driver.controller)
    out = agent.act(obs)
    assert not out.uncertainty_triggered and len(prompts) == calls
    assert out.control == Control(*pid.control(waypoints, obs.speed))


@pytest.mark.slow
def test_driver_plus_lm_drives_closed_loop_and_counts_its_corrections(tiny_lm, tiny_driver, tmp_path, capsys):
    out = tmp_path / "dl"
    assert main(["run", "--agent", "driver+lm", "--ckpt", str(tiny_driver), "--lm-ckpt", str(tiny_lm / "ck"),
                 "--uncertainty-threshold", "0", "--bench", "smoke", "--seeds", "1", "--limit", "1", "--out",
                 str(out), "--quiet", "--agent-hz", "0.5"]) == 0
    data = results(out)
    [r] = data["_checkpoint"]["records"]
    assert r["agent_mode"] == "driver+lm" and r["agent_calls"] > 3
    assert r["uncertainty_triggers"] == r["agent_calls"]  # threshold 0: every answer is a correction
    assert data["_checkpoint"]["global_record"]["uncertainty_triggers"] == r["uncertainty_triggers"]
    # Each correction logs the proposal it replaced; Table II per route compares with the driver alone.
    from promptdrive.collector.reader import RouteLog

    answers = RouteLog(out / r["log"]).agent_answers().values()
    assert answers and all(len(a["proposal"]) == 3 and len(a["proposal_waypoints"]) == 4 for a in answers)
    alone = tmp_path / "d"
    assert main(["run", "--agent", "driver", "--ckpt", str(tiny_driver), "--bench", "smoke", "--seeds", "1",
                 "--limit", "1", "--out", str(alone), "--quiet", "--agent-hz", "0.5"]) == 0
    capsys.readouterr()
    assert main(["corrections", str(alone), str(out), "--md", str(tmp_path / "t2.md")]) == 0
    text = capsys.readouterr().out
    assert text == (tmp_path / "t2.md").read_text() and text.startswith("| route | town | DS driver → +LM |")
    from promptdrive.evaluator.corrections import compare

    [row], totals = compare(alone, out)
    base = results(alone)["_checkpoint"]["records"][0]
    assert row["ds"] == (base["scores"]["score_composed"], r["scores"]["score_composed"])
    assert 0 < row["corrections"] <= r["uncertainty_triggers"] and row["changed"] <= row["corrections"]
    assert 0 < row["frames_compared"] == len(answers) and row["lm_closer"] <= row["frames_compared"]
    for kind, n in row["avoided"].items():
        assert base["infraction_counts"][kind] - r["infraction_counts"][kind] == n > 0
    for kind, n in row["caused"].items():
        assert r["infraction_counts"][kind] - base["infraction_counts"][kind] == n > 0
    assert f"| {r['route_id']} |" in text and "| **all** |" in text
    assert main(["corrections", str(out), str(alone)]) == 2  # the driver's evaluation comes first
    assert "expected an evaluation of --agent driver, then one of --agent driver+lm" in capsys.readouterr().err
    assert main(["run", "--agent", "driver+lm", "--ckpt", str(tiny_driver), "--bench", "smoke",
                 "--out", str(tmp_path / "x")]) == 2
    assert "needs --lm-ckpt" in capsys.readouterr().err


@pytest.mark.slow
def test_the_rule_floors_and_the_controller_ceiling_run_through_pd_eval(tmp_path, capsys):
    # smoke's grid-v1 route: its first light is red when the car comes; the plain rule knows no lights.
    from dataclasses import replace

    from promptdrive.evaluator.agents import AgentSpec
    from promptdrive.evaluator.run import evaluate
    from promptdrive.evaluator.table import table

    bench = replace(SMOKE, routes=SMOKE.routes[1:2])
    scored = {}
    for name in ("rule", "rule+lights", "expert-waypoints"):
        results = evaluate(bench, AgentSpec(name), [0], tmp_path / name, workers=1, quiet=True)
        record = results["_checkpoint"]["records"][0]
        scored[name] = record
        assert record["scores"]["score_route"] == 100.0, (name, record["status"])
    assert scored["rule"]["infractions"]["red_light"] and not scored["rule+lights"]["infractions"]["red_light"]
    assert scored["expert-waypoints"]["scores"]["score_composed"] >= 90.0  # the controller is not what fails
    text = table([tmp_path / n for n in scored])
    assert "expert-waypoints (privileged)" in text and "rule+lights" in text


@pytest.mark.slow
def test_rule_signs_stops_at_the_stop_signs_that_rule_lights_runs(tmp_path):
    # short's 400 m grid-stop-v1 route: a stop sign on the way, read by rule+signs from the camera alone.
    from dataclasses import replace

    from promptdrive.evaluator.agents import AgentSpec
    from promptdrive.evaluator.run import evaluate

    route = [r for r in BENCHMARKS["short"].routes if r.town == "grid-stop-v1" and r.length_m == 400.0][0]
    bench = replace(BENCHMARKS["short"], routes=(route,))
    scored = {}
    for name in ("rule+lights", "rule+signs"):
        results = evaluate(bench, AgentSpec(name), [0], tmp_path / name, workers=1, quiet=True)
        scored[name] = results["_checkpoint"]["records"][0]
    assert scored["rule+lights"]["infractions"]["stop_infraction"]
    assert not scored["rule+signs"]["infractions"]["stop_infraction"]
    assert scored["rule+signs"]["scores"]["score_route"] == 100.0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_the_expert_drives_every_route_of_every_shipped_benchmark(name, tmp_path):
    """A benchmark whose routes the expert cannot finish caps every agent's score (the highway benchmark's
    intersection route once crashed for every agent, the expert's 75.0 its ceiling)."""
    from promptdrive.evaluator.agents import AgentSpec
    from promptdrive.evaluator.run import evaluate

    results = evaluate(BENCHMARKS[name], AgentSpec("expert"), [0], tmp_path, workers=2, sensors="none", quiet=True)
    records = results["_checkpoint"]["records"]
    assert len(records) == len(BENCHMARKS[name].routes)
    for record in records:
        assert not record["failure"], (record["route_id"], record["town"], record["failure"])
        assert record["scores"]["score_route"] == 100.0, (record["route_id"], record["status"])


def test_a_checkpoint_trained_on_another_scene_version_is_refused():
    """An encoder trained on images the camera no longer draws (lamps on every side, hidden stop plates) is
    refused before any route runs, naming both versions; the same version is accepted."""
    import copy

    from promptdrive.collector.sensors.rig import SCENE_VERSION, SensorRig
    from promptdrive.evaluator.agents import AgentProblem, agent_geometry

    now = SensorRig("all").calibration()
    old = copy.deepcopy(now)
    del old["camera"]["scene_version"]  # recorded before there was one: version 1
    assert agent_geometry({"geometry": {"sensors": now}}, now) is not None
    with pytest.raises(AgentProblem, match=rf"scene version 1; this route's camera draws version {SCENE_VERSION}"):
        agent_geometry({"geometry": {"sensors": old}}, now)
    lidar_only = {"lidar": now["lidar"]}  # without a camera there is nothing to compare
    assert agent_geometry({"geometry": {"sensors": lidar_only}}, now) is not None
