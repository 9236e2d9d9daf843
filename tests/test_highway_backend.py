"""The highway-env backend against real highway-env: maps, routes, closed-loop expert drives, determinism."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

pytest.importorskip("highway_env")

from promptdrive.collector.backends.base import make_backend  # noqa: E402
from promptdrive.collector.backends.highway import HighwayBackend  # noqa: E402
from promptdrive.collector.expert import Expert  # noqa: E402
from promptdrive.collector.geometry import wrap_angle  # noqa: E402
from promptdrive.collector.infractions import InfractionMonitor  # noqa: E402
from promptdrive.common.definitions import COMMANDS  # noqa: E402
from promptdrive.collector.towns import TOWNS, towns_of  # noqa: E402
from promptdrive.collector.vehicle_model import BicycleModel  # noqa: E402

HIGHWAY_TOWNS = towns_of("highway")
LENGTH = 200.0  # [m] requested route length
SEED = 3  # every town's route at this seed is completed by the expert (checked below)
JUNCTION_COMMANDS = {COMMANDS["left"], COMMANDS["right"], COMMANDS["straight"]}


@pytest.fixture(scope="module")
def backend():
    b = HighwayBackend()
    yield b
    b.close()


def drive(backend, town, route, seed, density="medium", max_ticks=None):
    """The runner's loop with the expert; returns the monitor and the actor lists of every tick."""
    roadmap = backend.roadmap(town)
    ego = backend.start_route(town, route, seed, density)
    expert, model, monitor = Expert(route), BicycleModel(), InfractionMonitor(route, roadmap)
    cap = max_ticks or int((monitor.timeout + 2.0) / backend.dt)
    history = []
    for _ in range(cap):
        actors = backend.actors(ego)
        states = backend.signal_states(route, expert.tracker.s)
        decision = expert.act(ego, actors, states)
        ego = model.step(ego, decision.control)
        backend.step(ego)
        seen = backend.actors(ego)
        history.append(seen)
        monitor.update(backend.time, ego, seen, states)
        if monitor.done:
            break
    return monitor, history


def test_registered_and_named():
    assert HIGHWAY_TOWNS == ["highway-v1", "merge-v1", "roundabout-v1", "intersection-v1"]
    b = make_backend("highway")
    assert isinstance(b, HighwayBackend) and b.name == "highway" and b.dt == pytest.approx(0.05)
    b.close()


@pytest.mark.parametrize("town_id", HIGHWAY_TOWNS)
def test_roadmap(backend, town_id):
    town = TOWNS[town_id]
    backend.prepare(town)
    roadmap = backend.roadmap(town)
    assert backend.roadmap(town) is roadmap  # cached
    assert roadmap.town == town_id and roadmap.lanes
    for lane in roadmap.lanes:
        steps = np.linalg.norm(np.diff(lane.centre, axis=0), axis=1)  # sine lanes: s is not quite arc length
        assert steps.max() <= 1.1 and lane.width == pytest.approx(4.0) and lane.speed_limit > 0
    junction = [lane for lane in roadmap.lanes if lane.in_junction]
    if town_id in ("roundabout-v1", "intersection-v1"):
        assert junction
    else:
        assert not junction
    if town_id == "highway-v1":
        assert len(roadmap.lanes) == 4 and {lane.speed_limit for lane in roadmap.lanes} == {30.0}
    if town_id == "intersection-v1":
        assert len(junction) == 12  # 4 arms x (left, straight, right)


@pytest.mark.parametrize("town_id", HIGHWAY_TOWNS)
def test_sample_route(backend, town_id):
    town = TOWNS[town_id]
    roadmap = backend.roadmap(town)
    lane_ids = {lane.id for lane in roadmap.lanes}
    for seed in range(6):
        route = backend.sample_route(town, 7, seed, LENGTH)
        assert route.index == 7 and route.town == town_id and route.seed == seed and route.signals == []
        assert 100.0 <= route.length <= LENGTH + 1.0
        steps = np.linalg.norm(np.diff(route.dense, axis=0), axis=1)
        assert np.allclose(steps[:-1], 1.0, atol=0.01) and 0.0 < steps[-1] <= 1.0 + 1e-6  # chords of 1 m arcs
        for x, y in route.dense:
            lane, dist, _ = roadmap.nearest_lane(x, y)
            assert lane is not None and dist <= lane.width / 2 + 0.01, (seed, x, y, dist)
        assert route.edges and all(re.fullmatch(r"\w+:\w+:\d+", e) and e in lane_ids for e in route.edges)
        same = backend.sample_route(town, 0, seed, LENGTH)  # a pure function of (town, seed, length)
        assert np.array_equal(same.dense, route.dense) and same.edges == route.edges

        junction = np.flatnonzero(route.in_junction)
        if town_id in ("roundabout-v1", "intersection-v1"):
            assert len(junction) > 5
            (command,) = set(route.command[junction].tolist())
            assert command in JUNCTION_COMMANDS
            # The command matches the turn: heading change from the route's start to its end (world frame, CCW +).
            turn = wrap_angle(_heading(route.dense, len(route.dense) - 2) - _heading(route.dense, 0))
            expected = {COMMANDS["left"]: math.pi / 2, COMMANDS["right"]: -math.pi / 2, COMMANDS["straight"]: 0.0}
            assert abs(wrap_angle(turn - expected[command])) < math.radians(30), (seed, math.degrees(turn))
        elif town_id == "merge-v1":
            assert COMMANDS["change_lane_left"] in route.command and route.edges[-1] in ("b:c:1", "c:d:1")
        else:
            assert set(route.command.tolist()) == {COMMANDS["follow_lane"]} and len(route.edges) == 1


def _heading(dense: np.ndarray, i: int) -> float:
    d = dense[i + 1] - dense[i]
    return math.atan2(d[1], d[0])


def test_short_road_gives_whole_path(backend):
    route = backend.sample_route(TOWNS["intersection-v1"], 0, 1, 10_000.0)
    assert 200.0 < route.length < 260.0  # approach, crossing, exit: all of it


@pytest.mark.parametrize("town_id", HIGHWAY_TOWNS)
def test_expert_completes_route(backend, town_id):
    town = TOWNS[town_id]
    route = backend.sample_route(town, 0, SEED, LENGTH)
    monitor, history = drive(backend, town, route, SEED)
    score = monitor.score()
    assert score.status == "completed", score
    assert score.route_completion == 100.0 and score.driving_score == 100.0
    assert monitor.infractions == []
    assert any(history), "no traffic came near the ego"
    assert backend.time == pytest.approx(len(history) * backend.dt)


def test_start_state_and_actors(backend):
    town = TOWNS["merge-v1"]
    roadmap = backend.roadmap(town)
    route = backend.sample_route(town, 0, SEED, LENGTH)
    ego = backend.start_route(town, route, SEED, "high")
    assert (ego.x, ego.y) == pytest.approx(tuple(route.dense[0]))
    assert ego.yaw == pytest.approx(_heading(route.dense, 0)) and ego.speed == 0.0 and backend.time == 0.0
    everyone = backend.actors(ego, radius=1e4)
    assert [a.id for a in everyone] == sorted(a.id for a in everyone)
    assert all(math.hypot(a.x - ego.x, a.y - ego.y) > 10.0 for a in everyone if a.cls == "car")
    assert {a.cls for a in everyone} == {"car", "static"}  # merge-v0's obstacle at the end of the parallel lane
    for a in everyone:  # traffic is on the map's lanes: both use the same (x, -y) frame
        lane, dist, lane_yaw = roadmap.nearest_lane(a.x, a.y, a.yaw)
        assert dist < 1.0
        if a.cls == "car":
            assert abs(wrap_angle(a.yaw - lane_yaw)) < math.radians(30)
    near = backend.actors(ego, radius=60.0)
    assert all(math.hypot(a.x - ego.x, a.y - ego.y) <= 60.0 for a in near)
    assert {a.id for a in near} <= {a.id for a in everyone}


def test_deterministic_regardless_of_history(backend):
    """Same (town, route, seed, density): the same traffic, whatever ran before in the process."""
    highway, intersection = TOWNS["highway-v1"], TOWNS["intersection-v1"]
    r_highway = backend.sample_route(highway, 0, 5, LENGTH)
    r_intersection = backend.sample_route(intersection, 0, 5, LENGTH)
    first = drive(backend, highway, r_highway, 5, "high", max_ticks=100)[1]
    # intersection-v0's reset rewrites IDM parameters on the traffic class; the next highway route must not care.
    inter_first = drive(backend, intersection, r_intersection, 5, "high", max_ticks=100)[1]
    assert drive(backend, highway, r_highway, 5, "high", max_ticks=100)[1] == first
    assert drive(backend, intersection, r_intersection, 5, "high", max_ticks=100)[1] == inter_first
    assert any(first) and any(inter_first)
    fresh = HighwayBackend()
    assert drive(fresh, intersection, r_intersection, 5, "high", max_ticks=100)[1] == inter_first
    fresh.close()
    assert drive(backend, highway, r_highway, 6, "high", max_ticks=100)[1] != first  # the seed matters


def test_density_changes_traffic(backend):
    town = TOWNS["highway-v1"]
    route = backend.sample_route(town, 0, 2, LENGTH)
    counts = {}
    for density in ("low", "medium", "high"):
        ego = backend.start_route(town, route, 2, density)
        counts[density] = len(backend.actors(ego, radius=300.0))
    assert counts["low"] < counts["high"]
    with pytest.raises(ValueError):
        backend.start_route(town, route, 2, "rush-hour")


def test_building_a_map_mid_route_leaves_the_route_alone(backend, monkeypatch):
    """The first map or route of intersection-v0 resets a throwaway env (which retunes IDM) while a route runs."""
    from promptdrive.collector.backends import highway

    town = TOWNS["highway-v1"]
    route = backend.sample_route(town, 0, 4, LENGTH)
    reference = drive(backend, town, route, 4, "high", max_ticks=80)[1]

    ego = backend.start_route(town, route, 4, "high")
    expert, model = Expert(route), BicycleModel()
    seen = []
    for tick in range(80):
        if tick == 40:
            monkeypatch.setattr(highway, "_NETWORKS", {})
            backend.sample_route(TOWNS["intersection-v1"], 0, 4, LENGTH)
        ego = model.step(ego, expert.act(ego, backend.actors(ego), {}).control)
        backend.step(ego)
        seen.append(backend.actors(ego))
    assert seen == reference
