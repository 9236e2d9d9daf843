"""The waypoint controller (common/controller.py): its look-ahead geometry, its brake, and a closed loop through the
real bicycle model that every backend moves the ego with."""

import math

import numpy as np
import pytest

from promptdrive.collector import expert, vehicle_model
from promptdrive.collector.vehicle_model import BicycleModel
from promptdrive.collector.world import Control, EgoState
from promptdrive.common import controller
from promptdrive.common.controller import WaypointController, aim_point
from promptdrive.common.definitions import N_WAYPOINTS, WAYPOINT_DT

TICKS_PER_CALL = 2  # the agent's 10 Hz against the simulation's 20 Hz (pd-eval run --agent-hz)


def straight(speed: float) -> list[tuple[float, float]]:
    return [(speed * WAYPOINT_DT * (k + 1), 0.0) for k in range(N_WAYPOINTS)]


def test_the_controller_shares_the_cars_brake_and_the_experts_look_ahead():
    assert controller.FULL_BRAKE_DECEL == vehicle_model.MAX_DECEL
    assert controller.FULL_THROTTLE_ACCEL == vehicle_model.MAX_ACCEL
    assert controller.COAST_DECEL == vehicle_model.ROLLING_DECEL
    assert expert.AIM_DISTANCE_MIN is controller.AIM_DISTANCE_MIN and expert.AIM_TIME is controller.AIM_TIME


def test_the_aim_point_lies_along_the_plan_and_beyond_its_end():
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert aim_point(path, steps, 0.5) == pytest.approx([0.5, 0.0])
    assert aim_point(path, steps, 1.5) == pytest.approx([1.0, 0.5])  # round the corner, not across it
    assert aim_point(path, steps, 4.0) == pytest.approx([1.0, 3.0])  # extended along the last segment
    back = np.array([[0.0, 0.0], [0.5, -0.1], [0.8, -0.1], [0.9, -0.1], [0.6, -0.1]])  # a learned plan at a stop
    ahead = aim_point(back, np.linalg.norm(np.diff(back, axis=0), axis=1), 2.45)
    assert ahead[0] > 2.3 and abs(ahead[1]) < 0.3  # along its chord, not back along its last step
    steer, _, _ = WaypointController().control(back[1:], 1.5)
    assert abs(steer) < 0.2  # it once steered fully left here (the aim lay behind the car)
    standing = np.zeros((5, 2))
    assert aim_point(standing, np.zeros(4), 2.0) is None


def test_a_turn_out_of_a_stop_steers_before_the_car_moves():
    """Creeping into a left turn: the first waypoints lie within a metre, the turn after them. TransFuser's aim
    (the mean of w0 and w1) is straight ahead; this one reads the turn."""
    creeping_left = [(0.2, 0.0), (0.8, 0.05), (1.8, 0.5), (2.6, 1.6)]
    steer, throttle, brake = WaypointController().control(creeping_left, 0.0)
    assert steer > 0.1 and throttle > 0.0 and brake == 0.0
    steer, _, _ = WaypointController().control([(x, -y) for x, y in creeping_left], 0.0)
    assert steer < -0.1


@pytest.mark.parametrize("speed, plan, expected", [
    (6.0, straight(6.0), 0.0),  # on the plan: no brake
    (6.0, straight(5.0), (6.0 - 5.0) / controller.BRAKE_HORIZON / vehicle_model.MAX_DECEL),  # its slower speed
    (6.0, [(2.8, 0.0), (2.95, 0.0), (3.0, 0.0), (3.0, 0.0)], 6.0 ** 2 / (2 * 3.0) / vehicle_model.MAX_DECEL),  # a stop
    (0.2, [(0.0, 0.0)] * 4, 1.0),  # standing: held
])
def test_the_brake_asks_for_the_deceleration_the_plan_needs(speed, plan, expected):
    _, throttle, brake = WaypointController().control(plan, speed)
    assert brake == pytest.approx(expected, abs=1e-9)
    assert throttle == 0.0 or brake == 0.0


def drive(plan_of, ticks: int) -> list[EgoState]:
    """The controller at 10 Hz on a plan made from the car's state each call, through the bicycle model."""
    model, pid = BicycleModel(), WaypointController()
    ego, states, held = EgoState(0.0, 0.0, 0.0, 6.0), [], Control(0.0, 0.0, 0.0)
    for tick in range(ticks):
        if tick % TICKS_PER_CALL == 0:
            held = Control(*pid.control(plan_of(ego), ego.speed))
        ego = model.step(ego, held)
        states.append(ego)
    return states


def stop_plan(stop_x: float, decel: float = 2.5):
    """The expert's kind of plan towards a stop line at x = stop_x on the x axis (the car drives along it)."""
    def plan(ego: EgoState) -> list[tuple[float, float]]:
        gap = max(0.0, stop_x - ego.x)
        v = min(ego.speed, math.sqrt(2 * decel * gap))
        a = v * v / (2 * gap) if gap > 1e-3 else 0.0
        points = []
        for k in range(1, N_WAYPOINTS + 1):
            t = min(k * WAYPOINT_DT, v / a if a > 0 else 0.0)
            points.append((v * t - a * t * t / 2, 0.0))
        return points
    return plan


def test_a_planned_stop_is_driven_to_the_line_without_passing_it():
    states = drive(stop_plan(20.0), 200)
    assert states[-1].speed == 0.0
    assert 18.5 < states[-1].x <= 20.0
    braking = [-s.accel for s in states if s.speed > 0.5]  # the last of it is the hold (STOPPED_SPEED)
    assert max(braking) < 0.4 * vehicle_model.MAX_DECEL  # a stop, not an emergency stop


def test_a_bend_is_tracked_within_its_lane():
    """A circle of 25 m radius to the left at 6 m/s, the plan its next 4 × 0.5 s: the car stays within 0.5 m."""
    radius = 25.0

    def plan(ego: EgoState) -> list[tuple[float, float]]:
        here = math.atan2(ego.x, radius - ego.y)  # the car's angle round the centre (0, radius)
        points = []
        for k in range(1, N_WAYPOINTS + 1):
            a = here + 6.0 * k * WAYPOINT_DT / radius
            wx, wy = radius * math.sin(a), radius - radius * math.cos(a)
            dx, dy = wx - ego.x, wy - ego.y
            c, s = math.cos(ego.yaw), math.sin(ego.yaw)
            points.append((c * dx + s * dy, -s * dx + c * dy))
        return points

    states = drive(plan, 300)
    off = [abs(math.hypot(s.x, s.y - radius) - radius) for s in states[40:]]
    assert max(off) < 0.5


def test_the_rule_floor_aims_along_the_plan_from_its_place_on_it():
    """It locates itself by GPS and compass on the polyline of the plan's far targets and aims a look-ahead along
    it: back onto the line from beside it, round a corner past a target, straight on at the goal."""
    import math

    from promptdrive.collector.agent import Observation, SparsePlan
    from promptdrive.collector.geometry import gps_of
    from promptdrive.collector.world import Control
    from promptdrive.evaluator.rule_agents import LOOKAHEAD_MIN, RuleAgent

    targets = [(50.0, 0.0), (50.0, 50.0)]  # east 50 m, then north 50 m
    agent = RuleAgent()
    agent.setup(SparsePlan(targets=targets, gps=[gps_of(*t) for t in targets], commands=["follow_lane", "left"],
                           calibration={}, route_length=100.0))

    def aim(x, y, yaw, target_index, speed=0.0):
        tx, ty = targets[target_index]
        c, s = math.cos(yaw), math.sin(yaw)
        local = ((tx - x) * c + (ty - y) * s, -(tx - x) * s + (ty - y) * c)
        return np.array(agent._aim(Observation(time=0.0, speed=speed, last_control=Control(0.0, 0.0, 0.0),
                                               command="follow_lane", target_point=local, gps=gps_of(x, y),
                                               compass=yaw)))

    assert np.allclose(aim(0.0, 0.0, 0.0, 0), [LOOKAHEAD_MIN, 0.0])  # the first call sets off from the start
    assert np.allclose(aim(20.0, 2.0, 0.0, 0), [LOOKAHEAD_MIN, -2.0], atol=1e-6)  # 2 m left of it: back onto it
    # 3 m before the corner, facing east: 3 m to it, then north along the next leg.
    assert np.allclose(aim(47.0, 0.0, 0.0, 0), [3.0, LOOKAHEAD_MIN - 3.0], atol=1e-6)
    # Past the last target, facing north at speed: straight on along the last leg, farther at speed.
    assert np.allclose(aim(50.0, 52.0, math.pi / 2, 1, speed=10.0), [10.0 * 1.2, 0.0], atol=1e-6)


def test_a_capped_plan_keeps_the_path_and_slows_it():
    """driver+guard's safety layer: the learned plan no faster than the floor's brake allows, along its own path
    (it slows the plan, never steers it); a slower plan is left alone, and under the brake speed it holds."""
    from promptdrive.collector.geometry import point_segment_distance
    from promptdrive.common.controller import BRAKE_SPEED, capped_plan

    straight = [(4.0 * (k + 1), 0.0) for k in range(N_WAYPOINTS)]  # 8 m/s
    assert np.allclose(capped_plan(straight, 2.0), [(1.0 * (k + 1), 0.0) for k in range(N_WAYPOINTS)])
    assert capped_plan(straight, 10.0) == straight  # slower than the cap: unchanged
    assert capped_plan(straight, 0.5 * BRAKE_SPEED) == [(0.0, 0.0)] * N_WAYPOINTS
    # A left turn: every capped waypoint on the plan's polyline, k + 1 steps of 1 m along it, so the controller's
    # desired speed is the cap.
    turn = [(3.0, 0.5), (5.5, 2.0), (7.0, 4.5), (7.5, 7.5)]
    capped = np.array(capped_plan(turn, 2.0))
    path = np.vstack([np.zeros((1, 2)), np.array(turn)])
    lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
    for k, p in enumerate(capped):
        dist, t = point_segment_distance(p, path[:-1], path[1:])
        leg = int(np.argmin(dist))
        assert dist[leg] < 1e-9 and lengths[:leg].sum() + t[leg] * lengths[leg] == pytest.approx(k + 1.0)
    assert np.linalg.norm(capped[1] - capped[0]) / WAYPOINT_DT == pytest.approx(2.0, abs=0.05)
    _, throttle, brake = WaypointController().control(capped.tolist(), 8.0)
    assert brake > 0.0 and throttle == 0.0  # at 8 m/s against a 2 m/s plan


def test_a_plan_at_a_speed_keeps_the_path_and_spaces_it_by_that_speed():
    """A driver with a target-speed head drives its path at the head's speed: every waypoint on the path's polyline
    (extended along its last segment), k + 1 steps of speed · WAYPOINT_DT along it, faster or slower than the plan
    was; a path too short to have a direction (the plan at a standstill) is driven along the given one; under the
    brake speed it holds."""
    from promptdrive.collector.geometry import point_segment_distance
    from promptdrive.common.controller import BRAKE_SPEED, MIN_RETIMED_PATH, plan_at_speed

    turn = [(3.0, 0.5), (5.5, 2.0), (7.0, 4.5), (7.5, 7.5)]
    path = np.vstack([np.zeros((1, 2)), np.array(turn)])
    lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
    for speed in (2.0, 4.0):  # 1 m and 2 m per step: both inside the path's 10.9 m
        plan = np.array(plan_at_speed(turn, speed, (1.0, 0.0)))
        for k, p in enumerate(plan):
            dist, t = point_segment_distance(p, path[:-1], path[1:])
            leg = int(np.argmin(dist))
            assert dist[leg] < 1e-9
            assert lengths[:leg].sum() + t[leg] * lengths[leg] == pytest.approx((k + 1) * speed * WAYPOINT_DT)
        assert WaypointController().control(plan.tolist(), 0.0)[1] > 0.0  # from rest: throttle
    # Faster than the path is long: on along its last segment.
    fast = np.array(plan_at_speed(turn, 8.0, (1.0, 0.0)))
    last = (path[-1] - path[-2]) / lengths[-1]
    assert np.allclose(fast[-1], path[-1] + (4 * 8.0 * WAYPOINT_DT - lengths.sum()) * last)
    # A standing plan (the path shorter than MIN_RETIMED_PATH): along the direction given, here 45° left.
    direction = (math.sqrt(0.5), math.sqrt(0.5))
    short = [(0.1 * MIN_RETIMED_PATH, 0.0)] * N_WAYPOINTS
    along = np.array(plan_at_speed(short, 2.0, direction))
    assert np.allclose(along, [((k + 1) * direction[0], (k + 1) * direction[1]) for k in range(N_WAYPOINTS)])
    assert plan_at_speed(turn, 0.5 * BRAKE_SPEED, (1.0, 0.0)) == [(0.0, 0.0)] * N_WAYPOINTS


def test_the_standing_clock_counts_only_the_time_stood():
    from promptdrive.common.definitions import STANDING_SPEED, StandingClock

    clock = StandingClock()
    speeds = [3.0, 0.5 * STANDING_SPEED, 0.0, 0.0, 2.0, 0.0]
    assert [clock.update(0.5 * k, v) for k, v in enumerate(speeds)] == [0.0, 0.0, 0.5, 1.0, 0.0, 0.0]
