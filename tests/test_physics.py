"""The vehicle model punishes bad driving (a friction circle: a turn too fast for the grip runs wide), the careful
expert drives like a careful human (near the limit, curve speeds from the curvature, no harsh braking outside
logged emergencies), and the background traffic moves continuously."""

import json
import math

import numpy as np
import pytest

from promptdrive.collector.expert import EXPERT_PRESETS, EXPERT_VERSION, HARSH_DECEL, Expert
from promptdrive.collector.vehicle_model import (
    GRAVITY, MAX_STEER_ANGLE, MU_DRY, REAR_TO_CENTRE, ROAD_FRICTION, WHEELBASE, BicycleModel,
)
from promptdrive.collector.world import Control, EgoState

from conftest import drive_loop


def kinematic_radius(steer: float) -> float:
    """[m] the radius of the centre's circle that the steer asks for (no slip)."""
    delta = steer * MAX_STEER_ANGLE
    beta = math.atan(REAR_TO_CENTRE / WHEELBASE * math.tan(delta))
    return WHEELBASE / (math.tan(delta) * math.cos(beta))


def driven_radius(model: BicycleModel, speed: float, steer: float, seconds: float = 1.0) -> tuple[float, float]:
    """([m] the radius of the path driven from `speed` with a fixed steer (coasting), from the heading change over
    the distance; [m/s] the mean speed)."""
    ego = EgoState(0.0, 0.0, 0.0, speed)
    distance = turned = 0.0
    ticks = int(seconds / model.dt)
    for _ in range(ticks):
        nxt = model.step(ego, Control(steer, 0.0, 0.0))
        distance += math.hypot(nxt.x - ego.x, nxt.y - ego.y)
        turned += nxt.yaw_rate * model.dt
        ego = nxt
    return distance / abs(turned), distance / (ticks * model.dt)


@pytest.mark.parametrize("surface", sorted(ROAD_FRICTION))
def test_a_turn_holds_iff_v2_over_r_is_within_mu_g(surface):
    mu = ROAD_FRICTION[surface]
    model = BicycleModel(mu=mu)
    checked = {True: 0, False: 0}
    for speed in (4.0, 8.0, 12.0, 16.0, 20.0):
        for steer in (0.05, 0.1, 0.2, 0.4):
            r = kinematic_radius(steer)
            demand = speed ** 2 / r  # [m/s^2]
            if abs(demand / (mu * GRAVITY) - 1) < 0.1:
                continue  # within the tolerance band of the limit (the speed drifts while coasting)
            driven, mean_speed = driven_radius(model, speed, steer)
            holds = demand <= mu * GRAVITY
            checked[holds] += 1
            if holds:
                assert driven == pytest.approx(r, rel=0.05), (speed, steer)
            else:  # under-steer: the car runs wide, on the circle the grip allows
                assert driven > r, (speed, steer)
                assert driven == pytest.approx(mean_speed ** 2 / (mu * GRAVITY), rel=0.05), (speed, steer)
    assert checked[True] >= 3 and checked[False] >= 3


def test_braking_and_accelerating_are_cut_to_the_grip():
    for surface, mu in ROAD_FRICTION.items():
        model = BicycleModel(mu=mu)
        ego = EgoState(0, 0, 0, 15.0)
        after = model.step(ego, Control(0.0, 0.0, 1.0))  # full brake: 8 m/s^2 asked
        # The tyres give at most the grip; rolling resistance and drag come on top.
        assert -after.accel == pytest.approx(min(8.0, mu * GRAVITY) + 0.15 + 0.002 * 15 ** 2, abs=0.01)
    dry = BicycleModel(mu=MU_DRY)
    assert not dry.step(EgoState(0, 0, 0, 5.0), Control(0.1, 0.5, 0.0)).skidding


def test_a_driver_too_fast_for_a_junction_turn_leaves_its_lane(sumo_backend, grid_town):
    """The expert's steering, but at 14 m/s through a turn of ~10 m radius (~20 m/s^2 asked of 8.8 available):
    it runs wide and the monitor sees it leave the route's lanes; the same steering at the careful expert's speeds
    stays in lane."""
    from promptdrive.common.definitions import COMMANDS

    for seed in range(60):
        route = sumo_backend.sample_route(grid_town, seed, seed, 200.0)
        if (np.isin(route.command, (COMMANDS["left"], COMMANDS["right"])) & route.in_junction).any():
            break
    steering = Expert(route)

    def fast(ego, actors, states):
        steer = steering.act(ego, [], {}).control.steer
        return Control(steer, 1.0 if ego.speed < 14.0 else 0.0, 0.0)

    skids = []
    monitor, _ = drive_loop(sumo_backend, grid_town, route, seed, fast, density="low",
                            on_tick=lambda backend, ego: skids.append(ego.skidding))
    kinds = {i.kind for i in monitor.infractions}
    assert any(skids) and kinds & {"outside_route_lanes", "route_deviation"}, kinds
    careful = Expert(route)
    skids.clear()
    monitor, _ = drive_loop(sumo_backend, grid_town, route, seed,
                            lambda ego, actors, states: careful.act(ego, [], {}).control, density="low",
                            on_tick=lambda backend, ego: skids.append(ego.skidding))
    assert not any(skids)
    assert not {i.kind for i in monitor.infractions} & {"outside_route_lanes", "route_deviation"}


@pytest.fixture(scope="module")
def careful_run(tmp_path_factory):
    from promptdrive.collector.collect import collect
    from promptdrive.collector.config import CollectConfig

    run = tmp_path_factory.mktemp("careful") / "run"
    collect(CollectConfig(routes=6, towns=["grid-v1", "grid-large-v1", "spider-v1"], route_length=300.0, seed=4,
                          sensors="none", record_hz=20.0, density="medium"), run, 2, quiet=True)
    return run


@pytest.mark.slow
def test_the_careful_expert_cruises_near_the_limit_without_harsh_braking(careful_run):
    from promptdrive.collector.reader import RouteLog

    shares, harsh, emergencies = [], 0, 0
    for path in sorted((careful_run / "routes").glob("*.mcap")):
        log = RouteLog(path)
        expert = json.loads(log.metadata["expert"])
        assert expert["name"] == "careful" and expert["version"] == EXPERT_VERSION
        vehicle = json.loads(log.metadata["vehicle"])
        assert vehicle["length_m"] == 4.6 and vehicle["width_m"] == 2.0 and 0.4 <= vehicle["mu"] <= 0.9
        assert log.summary["status"] == "completed"
        previous_emergency = False
        for f in log.frames(sensors=False):
            e = f.ego
            # Cruising: steady on a plain road (in a junction the lane's speed is the turn's, not a cruise).
            if f.cause == "lane" and e.speed > 1.0 and abs(e.accel) < 0.5 and not f.affordances.in_junction:
                shares.append(e.speed / e.speed_limit)
            assert e.speed <= e.speed_limit + 0.3  # never over the limit
            if e.accel < -HARSH_DECEL:
                harsh += 1
                emergencies += previous_emergency or f.reason.startswith("emergency")
            previous_emergency = f.reason.startswith("emergency")
    assert np.median(shares) >= 0.7
    assert harsh == emergencies  # every hard braking is a logged emergency


def test_the_paper_preset_keeps_6_5_m_s():
    cfg = EXPERT_PRESETS["paper"]
    assert cfg.cruise_speed == 6.5 and cfg.turn_speed == 4.0


def test_background_vehicles_change_lanes_continuously(sumo_backend, grid_town):
    """No vehicle jumps sideways: between two SUMO steps its displacement across its heading stays small."""
    route = sumo_backend.sample_route(grid_town, 7, 7, 300.0)
    expert = Expert(route)
    previous: dict = {}
    worst = [0.0]

    def watch(backend, ego):
        actors = {a.id: a for a in backend.actors(ego, 80.0) if a.cls not in ("pedestrian", "static")}
        for aid, a in actors.items():
            b = previous.get(aid)
            if b is not None:
                dx, dy = a.x - b.x, a.y - b.y
                worst[0] = max(worst[0], abs(-math.sin(b.yaw) * dx + math.cos(b.yaw) * dy))
        previous.clear()
        previous.update(actors)

    drive_loop(sumo_backend, grid_town, route, 7, lambda ego, actors, states: expert.act(ego, actors, states).control,
               density="high", on_tick=watch, max_ticks=20 * 60)
    assert 0.0 < worst[0] < 1.0  # a 3.2 m lane change in one step would show here
