"""The expert on small inline scenes, as the infraction tests are: a scripted actor, the bicycle model, the monitor.

The collision scenes are the expert's own faults found in dense SUMO routes (an unprotected left turn into an
oncoming car turning into the same exit, a pedestrian standing on the road followed as if a car, a pedestrian
grazed while accelerating), a deadlock behind a standing car, a cut-in and sudden braking ahead."""

import math

import numpy as np
import pytest

from promptdrive.collector.expert import HARSH_DECEL, QUEUE_PASS, QUEUE_WAIT, Expert
from promptdrive.collector.infractions import InfractionMonitor
from promptdrive.collector.roadmap import Lane, RoadMap
from promptdrive.collector.routes import Route, RoutePiece, Signal
from promptdrive.common.definitions import COMMANDS
from promptdrive.collector.vehicle_model import EGO_LENGTH, EGO_WIDTH, BicycleModel
from promptdrive.collector.world import Actor, EgoState

DT = 0.05
LANE = 3.2  # [m]
LIMIT = 12.0  # [m/s]


def straight_road(length=220.0, same_direction_lanes=2):
    """An eastbound road along y = 0 (the route's lane, rightmost), with `same_direction_lanes` lanes and one
    westbound lane beyond them."""
    route = Route.from_pieces(0, "scene", 0, ["a"], [RoutePiece(np.array([[0.0, 0.0], [length, 0.0]]), LANE, LIMIT)])
    lanes = [Lane(f"a_{k}", np.array([[-50.0, k * LANE], [length + 50, k * LANE]]), LANE, LIMIT, index=k,
                  count=same_direction_lanes) for k in range(same_direction_lanes)]
    y_back = same_direction_lanes * LANE
    lanes.append(Lane("b_0", np.array([[length + 50, y_back], [-50.0, y_back]]), LANE, LIMIT))
    return route, RoadMap("scene", lanes)


def left_turn_junction():
    """Eastbound to x = 100, a left turn (radius 8 m) through a junction, then north; the oncoming westbound lane at
    y = 3.2 turns right into the same northbound exit."""
    r = 8.0
    arc = np.array([[100 + r * math.sin(a), r - r * math.cos(a)] for a in np.linspace(0, math.pi / 2, 12)])
    pieces = [RoutePiece(np.array([[0.0, 0.0], [100.0, 0.0]]), LANE, LIMIT),
              RoutePiece(arc, LANE, 6.0, in_junction=True, command=COMMANDS["left"]),
              RoutePiece(np.array([[108.0, 8.0], [108.0, 120.0]]), LANE, LIMIT)]
    route = Route.from_pieces(0, "junction", 0, ["a", ":j", "n"], pieces)
    lanes = [Lane("a_0", np.array([[-50.0, 0.0], [100.0, 0.0]]), LANE, LIMIT),
             Lane("w_0", np.array([[200.0, LANE], [112.0, LANE]]), LANE, LIMIT),
             Lane(":j_0", arc, LANE, 6.0, in_junction=True),
             Lane(":j_1", np.array([[112.0, LANE], [108.0, 8.0]]), LANE, 6.0, in_junction=True),
             Lane("n_0", np.array([[108.0, 8.0], [108.0, 150.0]]), LANE, LIMIT)]
    return route, RoadMap("junction", lanes)


def along(points: np.ndarray, distance: float) -> tuple[float, float, float]:
    """Pose `distance` metres along a polyline (held at its end)."""
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    k = 0
    while k < len(lengths) - 1 and distance > lengths[k]:
        distance -= lengths[k]
        k += 1
    u = min(distance / lengths[k], 1.0)
    p = points[k] + seg[k] * u
    return float(p[0]), float(p[1]), math.atan2(seg[k, 1], seg[k, 0])


def clearance(ego: EgoState, a: Actor) -> float:
    """[m] gap between the ego's box and the other's centre, less the other's half width (a pedestrian's box)."""
    c, s = math.cos(ego.yaw), math.sin(ego.yaw)
    dx, dy = a.x - ego.x, a.y - ego.y
    lon, lat = dx * c + dy * s, -dx * s + dy * c
    return math.hypot(max(abs(lon) - EGO_LENGTH / 2, 0.0), max(abs(lat) - EGO_WIDTH / 2, 0.0)) - a.width / 2


def drive(route, roadmap, actors_at, seconds=60.0, speed=0.0, states_at=lambda t: {}):
    """Run the scene; returns the expert, the monitor, the decisions with the actors and the ego states (per tick)."""
    expert = Expert(route, dt=DT, roadmap=roadmap)
    model = BicycleModel(dt=DT)
    monitor = InfractionMonitor(route, roadmap)
    ego = EgoState(float(route.dense[0, 0]), float(route.dense[0, 1]), 0.0 if route.dense[1, 0] > route.dense[0, 0]
                   else math.pi / 2, speed)
    t, actors = 0.0, actors_at(0.0)
    decisions, egos = [], []
    while not monitor.done and t < seconds:
        decision = expert.act(ego, actors, states_at(t))
        ego = model.step(ego, decision.control)
        t += DT
        actors = actors_at(t)
        monitor.update(t, ego, actors, states_at(t))
        decisions.append((decision, [a for a in actors]))
        egos.append(ego)
    return expert, monitor, decisions, egos


def signalled_road(kind):
    """The straight road with a junction at x = 100-110 whose entry a traffic light or a stop sign controls."""
    pieces = [RoutePiece(np.array([[0.0, 0.0], [100.0, 0.0]]), LANE, LIMIT),
              RoutePiece(np.array([[100.0, 0.0], [110.0, 0.0]]), LANE, LIMIT, in_junction=True,
                         command=COMMANDS["straight"], signal=Signal(kind, "j1", 0)),
              RoutePiece(np.array([[110.0, 0.0], [220.0, 0.0]]), LANE, LIMIT)]
    route = Route.from_pieces(0, "signal", 0, ["a", ":j", "b"], pieces)
    _, roadmap = straight_road()
    return route, roadmap


def collisions(monitor):
    return [i for i in monitor.infractions if i.kind.startswith("collision")]


def test_an_unprotected_left_turn_waits_for_the_oncoming_car_turning_into_the_same_exit():
    route, roadmap = left_turn_junction()
    oncoming_path = np.array([[190.0, LANE], [112.0, LANE], [108.0, 8.0], [108.0, 150.0]])
    start = 6.0  # [s] timed to meet the ego in the junction

    def actors(t):
        if t < start:
            return [Actor("v1", "car", 190.0, LANE, math.pi, 4.5, 1.8, 1.5, 0.0)]
        x, y, yaw = along(oncoming_path, 9.0 * (t - start))
        return [Actor("v1", "car", x, y, yaw, 4.5, 1.8, 1.5, 9.0)]

    expert, monitor, decisions, egos = drive(route, roadmap, actors)
    assert not collisions(monitor), collisions(monitor)
    assert monitor.status == "completed"
    waited = [d for d, _ in decisions if d.cause == "yield" and d.blocker_id == "v1"]
    assert waited and "coming the other way" in waited[0].reason
    # The ego waited outside the junction, not in the oncoming car's way.
    entry = min(k for k in range(len(route.dense)) if route.in_junction[k])
    assert all(e.x + EGO_LENGTH / 2 < route.dense[entry, 0] + 0.6 for (d, _), e in zip(decisions, egos)
               if d.blocker_id == "v1" and e.speed < 0.05)


def test_a_pedestrian_standing_on_the_road_is_waited_for_never_followed():
    route, roadmap = straight_road()

    def actors(t):  # walked along the lane, stands there for 15 s, then steps off to the left
        if t < 15.0:
            return [Actor("p1", "pedestrian", 60.0, 0.0, 0.0, 0.5, 0.5, 1.8, 0.0)]
        y = min(1.4 * (t - 15.0), 7.0)
        return [Actor("p1", "pedestrian", 60.0, y, math.pi / 2, 0.5, 0.5, 1.8, 1.4 if y < 7.0 else 0.0)]

    expert, monitor, decisions, egos = drive(route, roadmap, actors)
    assert not collisions(monitor) and monitor.status == "completed"
    about = [d for d, _ in decisions if d.blocker_id == "p1"]
    assert about and all(d.cause == "yield" and "following" not in d.reason for d in about)
    stood = [e for (d, _), e in zip(decisions, egos) if d.blocker_id == "p1" and e.speed < 0.05]
    assert stood and min(60.0 - 0.25 - (e.x + EGO_LENGTH / 2) for e in stood) >= 3.0  # stopped short of them
    assert min(clearance(e, a) for (_, acts), e in zip(decisions, egos) for a in acts) >= 1.0


def test_a_pedestrian_clearing_the_lane_is_not_grazed_by_an_accelerating_ego():
    route, roadmap = straight_road()

    def actors(t):  # crosses from the right, leaving the ego's lane about when the ego arrives
        y = -5.0 + 1.4 * t
        return [Actor("p1", "pedestrian", 30.0, y, math.pi / 2, 0.5, 0.5, 1.8, 1.4)] if y < 9.0 else []

    expert, monitor, decisions, egos = drive(route, roadmap, actors)
    assert not collisions(monitor) and monitor.status == "completed"
    gaps = [clearance(e, a) for (_, acts), e in zip(decisions, egos) for a in acts]
    assert min(gaps) >= 0.8, f"passed the pedestrian {min(gaps):.2f} m away"


@pytest.mark.parametrize("free_lane", [True, False])
def test_a_deadlock_behind_a_standing_car_is_resolved_by_overtaking_when_a_lane_is_free(free_lane):
    route, roadmap = straight_road(same_direction_lanes=2 if free_lane else 1)
    parked = Actor("car1", "car", 80.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0)

    expert, monitor, decisions, egos = drive(route, roadmap, lambda t: [parked], seconds=60.0)
    assert not collisions(monitor)
    if free_lane:
        assert monitor.status == "completed"
        assert {e["resolution"] for e in expert.events} == {"overtaking on the left"}
        assert max(e.y for e in egos) == pytest.approx(LANE, abs=0.5)  # in the next lane while passing
        assert abs(egos[-1].y) < 0.3  # and back in its own
        assert not [i for i in monitor.infractions if i.kind == "outside_route_lanes"]
        assert any(d.cause == "overtake" for d, _ in decisions)
    else:
        assert monitor.status != "completed" and egos[-1].speed < 0.05  # no lane to pass in: it waits
        assert expert.events and expert.events[-1]["resolution"] == "waiting: no lane to pass in"


def test_a_queue_is_waited_in_until_its_head_is_stuck_then_passed_whole():
    """Standing behind a cyclist that stands behind a parked car (a queue) is waiting while the queue's head may yet
    go on; once the head has stood QUEUE_WAIT with nothing ahead of it, the ego passes both in the free lane (SUMO's
    cyclists never pass a parked car: the expert waited behind one until the route was blocked). A car standing in
    the next lane behind the ego is not traffic coming up that lane."""
    route, roadmap = straight_road()
    queue = [Actor("bike1", "bicycle", 82.0, 0.0, 0.0, 1.8, 0.6, 1.7, 0.0),
             Actor("car1", "car", 87.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0),
             Actor("behind", "car", 55.0, LANE, 0.0, 4.5, 1.8, 1.5, 0.0)]
    expert, monitor, decisions, egos = drive(route, roadmap, lambda t: queue, seconds=70.0)
    assert not collisions(monitor) and monitor.status == "completed"
    pulled_out = next(k for k, e in enumerate(egos) if e.y > 0.3) * DT
    assert pulled_out > QUEUE_WAIT  # the head stands from t = 0
    assert [e["resolution"] for e in expert.events if e["resolution"].startswith("overtaking")] == [
        "overtaking on the left"]
    assert max(e.y for e in egos) == pytest.approx(LANE, abs=0.5) and abs(egos[-1].y) < 0.3
    passing = [d for d, _ in decisions if d.cause == "overtake"]
    assert passing and passing[0].blocker_id == "bike1"


@pytest.mark.parametrize("length", [QUEUE_PASS, QUEUE_PASS + 1])
def test_a_queue_longer_than_queue_pass_is_traffic_not_a_deadlock(length):
    """QUEUE_PASS standing vehicles in line, stuck: passed; one more: waited in, however long they stand."""
    route, roadmap = straight_road()
    queue = [Actor(f"car{k}", "car", 80.0 + 7.0 * k, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0) for k in range(length)]
    expert, monitor, decisions, egos = drive(route, roadmap, lambda t: queue, seconds=70.0)
    assert not collisions(monitor)
    overtakes = [e for e in expert.events if e["resolution"].startswith("overtaking")]
    if length <= QUEUE_PASS:
        assert overtakes and monitor.status == "completed" and abs(egos[-1].y) < 0.3
    else:
        assert not overtakes and max(e.y for e in egos) < 0.3 and egos[-1].speed < 0.05


def test_a_car_cutting_in_close_ahead_is_followed_without_contact():
    route, roadmap = straight_road()

    car = {"x": -8.0, "v": 12.0, "t": 0.0}

    def actors(t):  # beside-behind in the left lane, 4 m/s faster; changes in over 2.5 s once ahead, then slows
        t_change = 7.0  # its rear about 3 m ahead of the ego's front bumper by then
        if t > car["t"]:
            if t > t_change:
                car["v"] = max(7.0, car["v"] - 1.5 * DT)
            car["x"] += car["v"] * DT
            car["t"] = t
        u = min(1.0, max(0.0, (t - t_change) / 2.5))
        y = LANE * 0.5 * (1 + math.cos(math.pi * u))
        vy = -LANE * 0.5 * math.pi / 2.5 * math.sin(math.pi * u) if 0.0 < u < 1.0 else 0.0
        return [Actor("c1", "car", car["x"], y, math.atan2(vy, car["v"]), 4.5, 1.8, 1.5, math.hypot(car["v"], vy))]

    expert, monitor, decisions, egos = drive(route, roadmap, actors, speed=8.0)
    assert not collisions(monitor)
    followed = [d for d, _ in decisions if d.blocker_id == "c1"]
    assert followed and all(d.cause == "follow" for d in followed)


def test_sudden_braking_ahead_is_survived_with_an_emergency_stop_logged():
    route, roadmap = straight_road()
    lead = {"x": 25.0, "v": 10.0}

    def actors(t):  # cruises at 10 m/s, brakes at 6 m/s^2 to a stop at t = 4 s, stands
        if t >= 4.0:
            lead["v"] = max(0.0, lead["v"] - 6.0 * DT)
        lead["x"] += lead["v"] * DT
        return [Actor("c1", "car", lead["x"], 0.0, 0.0, 4.5, 1.8, 1.5, lead["v"])]

    expert, monitor, decisions, egos = drive(route, roadmap, actors, seconds=20.0, speed=10.0)
    assert not collisions(monitor)
    decels = np.diff([e.speed for e in egos]) / DT
    hard = [d for (d, _), a in zip(decisions[1:], decels) if a < -HARSH_DECEL]
    assert all(d.emergency for d in hard)  # any braking past the comfort bound is a logged emergency


def test_it_follows_a_slower_car_at_its_speed_keeping_a_gap():
    route, roadmap = straight_road(length=400.0)
    lead = {"x": 30.0}

    def actors(t):
        lead["x"] = 30.0 + 6.0 * t
        return [Actor("c1", "car", lead["x"], 0.0, 0.0, 4.5, 1.8, 1.5, 6.0)]

    expert, monitor, decisions, egos = drive(route, roadmap, actors, seconds=40.0)
    assert not collisions(monitor)
    late = [(d, e) for (d, acts), e in zip(decisions, egos)][-200:]  # the last 10 s
    assert all(d.cause == "follow" and d.blocker_id == "c1" for d, _ in late)
    assert np.mean([e.speed for _, e in late]) == pytest.approx(6.0, abs=0.3)
    gaps = [acts[0].x - 2.25 - (e.x + EGO_LENGTH / 2) for (_, acts), e in zip(decisions, egos)]
    assert min(gaps) >= 2.5  # about STOP_GAP_VEHICLE, never closer


def test_it_stops_at_a_red_light_before_the_line_and_goes_on_green():
    route, roadmap = signalled_road("traffic_light")
    green_at = 20.0
    expert, monitor, decisions, egos = drive(route, roadmap, lambda t: [], seconds=60.0,
                                             states_at=lambda t: {0: "r" if t < green_at else "G"})
    assert monitor.status == "completed" and not monitor.infractions
    waiting = [e for (d, _), e in zip(decisions, egos) if e.speed < 0.05 and d.cause == "red_light"]
    assert waiting
    fronts = [e.x + EGO_LENGTH / 2 for e in waiting]
    line = route.signals[0].s_stop
    assert line - 3.0 <= min(fronts) and max(fronts) < line  # short of the stop line, within 3 m of it
    moving_again = next(k for k, e in enumerate(egos) if k * DT > green_at and e.speed > 1.0)
    assert moving_again * DT < green_at + 3.0


def test_it_stops_fully_at_a_stop_sign_then_goes():
    route, roadmap = signalled_road("stop_sign")
    expert, monitor, decisions, egos = drive(route, roadmap, lambda t: [], seconds=60.0,
                                             states_at=lambda t: {0: "s"})
    assert monitor.status == "completed" and not monitor.infractions  # a full stop in the zone
    stopped = [e for e in egos if e.speed < 0.05 and e.x > 50.0]
    line = route.signals[0].s_stop
    assert stopped and line - 5.0 <= max(e.x + EGO_LENGTH / 2 for e in stopped) < line  # in the stop zone


def test_it_yields_to_a_car_crossing_its_path_at_the_junction_entry():
    route, roadmap = signalled_road("stop_sign")
    route.signals.clear()  # an unsignalled junction: only the crossing car makes the ego wait

    def actors(t):  # a northbound car crossing x = 105 at 8 m/s, timed to be in the junction when the ego arrives
        return [Actor("c1", "car", 105.0, -85.0 + 8.0 * t, math.pi / 2, 4.5, 1.8, 1.5, 8.0)]

    expert, monitor, decisions, egos = drive(route, roadmap, actors, seconds=60.0)
    assert not collisions(monitor) and monitor.status == "completed"
    yielded = [(d, e) for (d, _), e in zip(decisions, egos) if d.cause == "yield" and d.blocker_id == "c1"]
    assert yielded
    stood = [e for _, e in yielded if e.speed < 0.05]
    entry = next(k for k in range(len(route.dense)) if route.in_junction[k]) * 1.0
    assert all(e.x + EGO_LENGTH / 2 < entry for e in stood)  # it waits at the entry, not inside
