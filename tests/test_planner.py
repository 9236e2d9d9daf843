"""The object-level planner (trainer/planner.py): its tokens, that what it is driven with is what the logs it is
trained on record, its training from a corpus, and its run through pd-eval as a privileged agent."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")

from promptdrive.collector.agent import AgentOutput, Perception
from promptdrive.collector.logformat import Affordances, ObjectFrame, RouteFrame
from promptdrive.collector.world import Control
from promptdrive.common.controller import WaypointController
from promptdrive.trainer import planner
from promptdrive.trainer.pd_train import main as train


def _object(oid: str, x: float, y: float, cls: str = "car") -> ObjectFrame:
    return ObjectFrame(oid, cls, x, y, 0.8, 4.5, 1.9, 1.5, 0.0, 2.0, 0.0, "same_lane", float(np.hypot(x, y)), None)


def _perception(objects, light=None, stop=None, points=30) -> Perception:
    plan = RouteFrame(4, "follow_lane", [40.0, 1.0], [0.0, 0.0], 4, [[float(k + 1), 0.0] for k in range(points)],
                      10.0, 500.0)
    lane = {"index": 0, "count": 1, "width": 3.2, "offset": 0.0}
    return Perception(objects, plan, Affordances(light, stop, False, None, False, False, False, False, False, False,
                                                 lane))


def test_tokens_hold_the_nearest_objects_the_route_ahead_the_light_and_the_sign():
    far = _object("v9", 45.0, 0.0)  # beyond OBJECT_RANGE
    near, nearer = _object("v1", 12.0, 0.0), _object("p1", 6.0, 2.0, "pedestrian")
    feats, types, real = planner.tokens_of(5.0, _perception([far, near, nearer], {"id": "L", "state": "red",
                                                                                 "distance": 20.0},
                                                            {"id": "S", "distance": 30.0}))
    assert feats.shape == (planner.TOKENS, planner.FEATURES)
    assert types[0] == planner.EGO and feats[0, 0] == pytest.approx(0.5)
    objects = np.flatnonzero(types == planner.OBJECT)
    assert real[objects].sum() == 2  # the car 45 m away is left out
    assert feats[objects[0], 0] == pytest.approx(6.0 / planner.POSITION_SCALE)  # nearest first: the pedestrian
    assert feats[objects[0], 8 + planner.CLASS_GROUPS["pedestrian"]] == 1.0
    route = np.flatnonzero(real & (types == planner.ROUTE))
    assert len(route) == planner.MAX_ROUTE and feats[route[0], 0] == pytest.approx(3.0 / planner.POSITION_SCALE)
    light = np.flatnonzero(real & (types == planner.LIGHT))
    assert len(light) == 1 and feats[light[0], planner.LIGHTS.index("red")] == 1.0
    assert feats[light[0], 3] == pytest.approx(20.0 / planner.FAR_SCALE)
    assert real[types == planner.SIGN].sum() == 1
    _, types, real = planner.tokens_of(0.0, _perception([], points=4))
    assert not real[types == planner.LIGHT].any() and real[types == planner.ROUTE].sum() == 1  # 4 points: one 3 m


class _Recorder:
    """Drives the expert's plan (as expert-waypoints) and keeps the perception it was given at every call."""

    def setup(self, plan) -> None:
        self.controller, self.seen = WaypointController(), []

    def act(self, obs, view) -> AgentOutput:
        self.seen.append(view.perception)
        return AgentOutput(Control(*self.controller.control(view.waypoints, obs.speed)), waypoints=view.waypoints)


def test_the_live_perception_is_what_the_log_records_at_the_same_frame(sumo_backend, tmp_path):
    from promptdrive.collector.config import CollectConfig, RouteSpec
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.runner import run_route

    route = RouteSpec(0, "sumo", "grid-small-v1", 3, 100.0, "medium", "clear_noon")
    config = CollectConfig(routes=1, simulator="sumo", towns=["grid-small-v1"], seed=3, sensors="none")
    agent = _Recorder()
    row = run_route(sumo_backend, route, config, "live", tmp_path / "live.mcap", agent=agent, agent_hz=10.0,
                    agent_privileged=True, traffic_seed=7)
    assert row.status == "ok", row.failure
    frames = list(RouteLog(tmp_path / "live.mcap").frames(sensors=False))
    assert len(frames) > 20
    with_objects = 0
    for frame in frames:  # the agent is called at 10 Hz from the first tick, frames are recorded at 2 Hz
        seen = agent.seen[round(frame.time * 10.0)]
        assert seen.objects == frame.objects and seen.plan == frame.plan and seen.affordances == frame.affordances
        with_objects += bool(frame.objects)
    assert with_objects > 0


def test_the_planner_trains_from_a_corpus_and_drives_through_pd_eval(tiny_corpus, tmp_path, capsys):
    from promptdrive.evaluator.pd_eval import main as pd_eval

    out = tmp_path / "planner"
    assert train(["planner", "--data", str(tiny_corpus / "corpus"), "--out", str(out), "--steps", "20",
                  "--train.batch_size", "16", "--quiet"]) == 0
    record = json.loads((out / planner.PLANNER_FILE).read_text())
    info = json.loads((tiny_corpus / "corpus" / "info.json").read_text())
    assert record["train_frames"] == info["counts"]["train"]  # a task-1 corpus: every row is a frame
    assert record["train_frames"] > 50 and record["validation_frames"] == info["counts"]["validation"]
    model, _ = planner.load_planner(out)
    waypoints = planner.plan_waypoints(model, 3.0, _perception([_object("v1", 10.0, 0.0)]))
    assert len(waypoints) == 4 and all(np.isfinite(waypoints).ravel())

    assert train(["planner", "--data", str(tiny_corpus / "corpus"), "--out", str(tiny_corpus / "corpus"),
                  "--steps", "2", "--quiet"]) == 2
    assert "corpus" in capsys.readouterr().err
    assert pd_eval(["run", "--agent", "planner", "--bench", "smoke", "--limit", "1", "--seeds", "1", "--out",
                    str(tmp_path / "eval")]) == 2  # no --ckpt
    assert "needs --ckpt" in capsys.readouterr().err
    assert pd_eval(["run", "--agent", "planner", "--ckpt", str(out), "--bench", "smoke", "--limit", "1", "--seeds",
                    "1", "--sensors", "none", "--out", str(tmp_path / "eval"), "--quiet"]) == 0
    results = json.loads((tmp_path / "eval" / "results.json").read_text())
    (record,) = results["_checkpoint"]["records"]
    # 20 steps drive badly, but they drive: no crash of the agent or the simulation
    assert not record["failure"].startswith(("error", "agent")) and record["agent_calls"] > 20
    from promptdrive.evaluator.table import table

    assert "planner (privileged)" in table([tmp_path / "eval"])
    # The same path with other weights is another model: its resume is refused by name (issue 24).
    run = ["run", "--agent", "planner", "--ckpt", str(out), "--bench", "smoke", "--limit", "1", "--seeds", "1",
           "--sensors", "none", "--out", str(tmp_path / "eval"), "--quiet"]
    assert pd_eval(run) == 0  # unchanged: resumed, nothing to do
    capsys.readouterr()
    assert train(["planner", "--data", str(tiny_corpus / "corpus"), "--out", str(out), "--steps", "20",
                  "--train.batch_size", "16", "--seed", "1", "--quiet"]) == 0
    before = (tmp_path / "eval" / "results.json").read_bytes()
    assert pd_eval(run) == 2
    assert "agent_content differ" in capsys.readouterr().err
    assert (tmp_path / "eval" / "results.json").read_bytes() == before
