"""Real SUMO routes: the expert drives clean; scripted bad drivers get exactly the infractions they earn."""

import math

import numpy as np
import pytest

from promptdrive.collector.expert import Expert
from promptdrive.collector.geometry import point_segment_distance
from promptdrive.collector.world import Control

from conftest import drive_loop


def route_with_light(backend, town, length=150.0):
    """The first route (by seed) of `town` that crosses a signalised junction."""
    for seed in range(50):
        route = backend.sample_route(town, seed, seed, length)
        if any(s.kind == "traffic_light" for s in route.signals):
            return seed, route
    raise AssertionError("no route with a traffic light")


def clear_traffic(backend, keep=("ego",)):
    """Take every background vehicle and pedestrian out and stop new ones, so only the scripted event can happen."""
    ls = backend.ls
    ls.simulation.setScale(0.0)
    ls.simulation.clearPending()
    for vid in ls.vehicle.getIDList():
        if vid not in keep:
            ls.vehicle.remove(vid)
    for pid in ls.person.getIDList():
        ls.person.remove(pid)


def set_lights(backend, colour):
    ls = backend.ls
    for tls in ls.trafficlight.getIDList():
        ls.trafficlight.setRedYellowGreenState(tls, colour * len(ls.trafficlight.getRedYellowGreenState(tls)))


def test_sampled_route_is_dense_on_lanes_and_deterministic(sumo_backend, grid_town):
    route = sumo_backend.sample_route(grid_town, 3, 3, 300.0)
    again = sumo_backend.sample_route(grid_town, 3, 3, 300.0)
    assert np.array_equal(route.dense, again.dense) and route.edges == again.edges
    assert 0.6 * 300 <= route.length <= 1.1 * 300
    gaps = np.linalg.norm(np.diff(route.dense, axis=0), axis=1)
    assert gaps[:-1] == pytest.approx(1.0, abs=0.05)  # 1 m of arc; chords across polyline corners are shorter
    roadmap = sumo_backend.roadmap(grid_town)
    for p, width in zip(route.dense, route.width):
        lane, dist, _ = roadmap.nearest_lane(*p)
        assert lane is not None and dist <= width / 2  # a lane change runs between two lanes' centres
    # Far targets are at most 50 m apart along the route and end at the goal.
    assert np.all(np.diff(route.far_index) <= 50) and route.far_index[-1] == len(route.dense) - 1
    # Every junction on the route has a turn command announced before it.
    for sig in route.signals:
        k = int(sig.s_stop)
        assert route.in_junction[k] and route.command[k - 5] in (1, 2, 3)


def test_expert_completes_a_route_cleanly(sumo_backend, grid_town):
    seed, route = route_with_light(sumo_backend, grid_town, 200.0)
    expert = Expert(route)
    monitor, poses = drive_loop(sumo_backend, grid_town, route, seed,
                                lambda ego, actors, states: expert.act(ego, actors, states).control,
                                density="medium")
    score = monitor.score()
    assert score.status == "completed" and score.route_completion == 100.0
    assert sum(score.counts.values()) == 0 and score.driving_score == 100.0
    # It kept to its lane: never more than 0.6 m from the route's centre line, turns included.
    a, b = route.dense[:-1], route.dense[1:]
    dists = [point_segment_distance(np.array([p.x, p.y]), a, b)[0].min() for p in poses]
    assert max(dists) < 0.6


def test_running_red_lights_costs_0_7_each(sumo_backend, grid_town):
    seed, route = route_with_light(sumo_backend, grid_town)
    blind = Expert(route)  # sees neither lights nor traffic

    def world(backend):
        clear_traffic(backend)
        set_lights(backend, "r")

    monitor, _ = drive_loop(sumo_backend, grid_town, route, seed,
                            lambda ego, actors, states: blind.act(ego, [], {}).control, script=world)
    score = monitor.score()
    lights = sum(s.kind == "traffic_light" for s in route.signals)
    assert score.counts["red_light"] == lights >= 1
    assert sum(score.counts.values()) == lights
    assert score.infraction_penalty == pytest.approx(0.7 ** lights)
    assert score.driving_score == pytest.approx(100 * 0.7 ** lights, abs=1e-3)


def test_hitting_a_stopped_car_costs_0_6_once(sumo_backend, grid_town):
    seed, route = route_with_light(sumo_backend, grid_town)
    blind = Expert(route)
    ls = sumo_backend.ls
    placed = []

    def world(backend):
        clear_traffic(backend, keep=("ego", "parked"))
        set_lights(backend, "G")
        if not placed:  # a car standing on the route 30 m ahead of the start
            p, q = route.dense[30], route.dense[31]
            yaw = math.atan2(q[1] - p[1], q[0] - p[0])
            ls.vehicle.add("parked", "ego_route", typeID="car", depart="now")
            ls.vehicle.moveToXY("parked", "", -1, p[0] + 2.25 * math.cos(yaw), p[1] + 2.25 * math.sin(yaw),
                                angle=90 - math.degrees(yaw), keepRoute=2)
            ls.vehicle.setSpeedMode("parked", 0)
            ls.vehicle.setSpeed("parked", 0.0)
            placed.append(True)

    monitor, _ = drive_loop(sumo_backend, grid_town, route, seed,
                            lambda ego, actors, states: blind.act(ego, [], {}).control, script=world)
    score = monitor.score()
    hits = [i for i in monitor.infractions if i.kind == "collision_vehicle"]
    assert len(hits) == 1 and hits[0].actor_id == "parked" and hits[0].actor_class == "car"
    assert sum(score.counts.values()) == 1
    assert score.infraction_penalty == pytest.approx(0.6) and score.status == "completed"


def test_driving_off_the_road_leaves_the_lanes_then_deviates(sumo_backend, grid_town):
    seed, route = route_with_light(sumo_backend, grid_town)

    ticks = []

    def off_road(ego, actors, states):  # half throttle; a hard right after 1 s, then straight on
        ticks.append(0)
        return Control(steer=-0.5 if 20 < len(ticks) <= 60 else 0.0, throttle=0.5)

    monitor, _ = drive_loop(sumo_backend, grid_town, route, seed, off_road, script=clear_traffic)
    score = monitor.score()
    kinds = [i.kind for i in monitor.infractions]
    # Off the road first; it may cross another street's lanes on its way, each excursion logged once.
    assert kinds[0] == "outside_route_lanes" and kinds[-1] == "route_deviation"
    assert set(kinds[:-1]) == {"outside_route_lanes"}
    assert score.status == "failed: route_deviation"
    assert score.route_completion < 50  # progress counts only within 10 m of the route
    assert score.infraction_penalty == pytest.approx(1 - score.outside_lanes_m / route.length, abs=1e-4)
    assert score.driving_score == pytest.approx(score.route_completion * score.infraction_penalty, abs=1e-2)
