"""The infraction monitor on scripted motion over a straight road: penalties, RC, terminal conditions."""

import math

import numpy as np
import pytest

from promptdrive.collector.infractions import InfractionMonitor
from promptdrive.collector.roadmap import Lane, RoadMap
from promptdrive.collector.routes import Route, RoutePiece, Signal
from promptdrive.collector.world import Actor, EgoState

DT = 0.05


def straight(length=200.0, signal=None):
    pieces = [RoutePiece(np.array([[0.0, 0.0], [100.0, 0.0]]), 3.2, 10.0)]
    if signal is not None:
        pieces.append(RoutePiece(np.array([[100.0, 0.0], [110.0, 0.0]]), 3.2, 10.0, in_junction=True, command=3,
                                 signal=signal))
    pieces.append(RoutePiece(np.array([[110.0 if signal else 100.0, 0.0], [length, 0.0]]), 3.2, 10.0))
    route = Route.from_pieces(0, "straight", 0, ["a", "b"], pieces)
    roadmap = RoadMap("straight", [Lane("a_0", np.array([[-50.0, 0.0], [length + 50, 0.0]]), 3.2, 10.0),
                                   Lane("b_0", np.array([[length + 50, 3.2], [-50.0, 3.2]]), 3.2, 10.0)])
    return route, roadmap


def run(monitor, path, actors=lambda t: [], states=lambda t: {}):
    """path(t) -> (x, y, yaw, speed); ticks until the monitor is done or path returns None."""
    t = 0.0
    while not monitor.done:
        t += DT
        p = path(t)
        if p is None:
            break
        monitor.update(t, EgoState(*p), actors(t), states(t))
    return monitor.score()


def test_clean_drive_completes_with_full_scores():
    route, roadmap = straight()
    score = run(InfractionMonitor(route, roadmap), lambda t: (min(5 * t, 200.0), 0.0, 0.0, 5.0))
    assert score.status == "completed"
    assert (score.route_completion, score.infraction_penalty, score.driving_score) == (100.0, 1.0, 100.0)
    assert sum(score.counts.values()) == 0


def test_pedestrian_and_vehicle_collisions_multiply_and_repeat_once_per_actor():
    route, roadmap = straight()
    walker = Actor("p1", "pedestrian", 50.0, 0.0, 0.0, 0.5, 0.5, 1.8, 0.0)
    parked = Actor("v1", "car", 120.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0)
    monitor = InfractionMonitor(route, roadmap)
    score = run(monitor, lambda t: (min(5 * t, 200.0), 0.0, 0.0, 5.0), actors=lambda t: [walker, parked])
    assert score.counts["collision_pedestrian"] == 1 and score.counts["collision_vehicle"] == 1
    assert score.infraction_penalty == pytest.approx(0.5 * 0.6)
    assert score.driving_score == pytest.approx(100 * 0.3)


def test_collision_while_standing_still_is_not_the_egos():
    route, roadmap = straight()
    rammer = Actor("v2", "car", 3.0, 0.0, math.pi, 4.5, 1.8, 1.5, 3.0)
    score = run(InfractionMonitor(route, roadmap), lambda t: (0.0, 0.0, 0.0, 0.0) if t < 2 else None,
                actors=lambda t: [rammer])
    assert score.counts["collision_vehicle"] == 0


def test_red_light_is_judged_at_the_stop_line():
    sig = Signal("traffic_light", "tl0", 0)
    route, roadmap = straight(signal=sig)
    path = lambda t: (min(5 * t, 200.0), 0.0, 0.0, 5.0)  # noqa: E731
    red = run(InfractionMonitor(route, roadmap), path, states=lambda t: {0: "r"})
    green = run(InfractionMonitor(route, roadmap), path, states=lambda t: {0: "G"})
    assert red.counts["red_light"] == 1 and red.infraction_penalty == pytest.approx(0.7)
    assert green.counts["red_light"] == 0 and green.infraction_penalty == 1.0


def test_stop_sign_needs_a_full_stop_in_the_zone():
    sig = Signal("stop_sign", "j0")
    route, roadmap = straight(signal=sig)

    def stopping(t):  # drives to 2 m short of the stop line (front bumper), waits 2 s, goes on
        x = min(5 * t, 100.0 - 2.0 - 2.3)
        if t > 25:
            x = min(100.0 - 4.3 + 5 * (t - 25), 200.0)
        return (x, 0.0, 0.0, 0.0 if 20.2 < t <= 25 else 5.0)

    rolling = run(InfractionMonitor(route, roadmap), lambda t: (min(5 * t, 200.0), 0.0, 0.0, 5.0),
                  states=lambda t: {0: "s"})
    stopped = run(InfractionMonitor(route, roadmap), stopping, states=lambda t: {0: "s"})
    assert rolling.counts["stop_sign"] == 1 and rolling.infraction_penalty == pytest.approx(0.8)
    assert stopped.counts["stop_sign"] == 0 and stopped.status == "completed"


def test_outside_lanes_scales_the_penalty_by_the_share_of_the_route():
    route, roadmap = straight()

    def swerve(t):  # 20 m of the 200 m route driven 3 m to the right of the lane centre
        x = min(5 * t, 200.0)
        return (x, -3.0 if 60 <= x < 80 else 0.0, 0.0, 5.0)

    score = run(InfractionMonitor(route, roadmap), swerve)
    assert score.counts["outside_route_lanes"] == 1
    # 20 m beside the lane plus the two 3 m side steps out and back.
    assert 20.0 <= score.outside_lanes_m <= 26.1
    assert score.infraction_penalty == pytest.approx(1 - score.outside_lanes_m / 200.0, abs=1e-4)


def test_wrong_way_counts_as_outside_lanes():
    route, roadmap = straight()
    # Driving the route's line but facing backwards (yaw pi) as if on the wrong side.
    score = run(InfractionMonitor(route, roadmap), lambda t: (min(5 * t, 50.0), 0.0, math.pi, 5.0) if t < 10 else None)
    assert score.counts["outside_route_lanes"] == 1 and score.outside_lanes_m > 40


def test_route_deviation_blocked_and_timeout_end_the_route_and_freeze_rc():
    route, roadmap = straight()
    deviate = run(InfractionMonitor(route, roadmap), lambda t: (5 * t, 5 * t if t > 10 else 0.0, 0.0, 5.0))
    assert deviate.status == "failed: route_deviation" and deviate.counts["route_deviation"] == 1
    assert 20 < deviate.route_completion < 40

    long_route, long_map = straight(400.0)  # its timeout (325 s) comes after 180 s blocked
    blocked = run(InfractionMonitor(long_route, long_map),
                  lambda t: (min(5 * t, 50.0), 0.0, 0.0, 0.0 if t > 10 else 5.0))
    assert blocked.status == "failed: blocked" and blocked.duration_s == pytest.approx(190.0, abs=0.1)
    assert blocked.route_completion == pytest.approx(100 * 50 / 400, abs=0.5)

    monitor = InfractionMonitor(route, roadmap)
    slow = run(monitor, lambda t: (min(1.0 * t, 200.0), 0.0, 0.0, 1.0))
    assert slow.status == "failed: timeout" and slow.duration_s == pytest.approx(monitor.timeout, abs=DT)
    assert slow.counts["timeout"] == 1 and slow.infraction_penalty == 1.0


def test_the_expert_arrives_at_the_end_of_a_100_m_route(sumo_backend, tmp_path):
    """It stops its centre 1 m short of the end (expert.GOAL_MARGIN): on a 100 m route that is 99.0 % of it,
    which the 99 % rule alone never counts as arrived (the route then timed out, standing at its goal)."""
    from promptdrive.collector.config import CollectConfig, RouteSpec
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.runner import run_route

    route = RouteSpec(0, "sumo", "grid-small-v1", 3, 100.0, "medium", "clear_noon")
    config = CollectConfig(routes=1, simulator="sumo", towns=["grid-small-v1"], seed=3, sensors="none")
    row = run_route(sumo_backend, route, config, "arrive", tmp_path / "arrive.mcap", traffic_seed=7)
    assert row.status == "ok", row.failure
    summary = RouteLog(tmp_path / "arrive.mcap").summary
    assert summary["status"] == "completed" and summary["route_completion"] == 100.0
    assert summary["duration_s"] < 60.0  # it did not stand at the goal until the route's time ran out
