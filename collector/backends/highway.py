"""highway-env 1.12 as a backend: its roads and IDM/MOBIL traffic around an ego driven by the runner's bicycle model.

highway-env never moves the ego. The ego is a vehicle of highway-env's road (`_Ego`) whose pose the runner sets each
tick, so traffic sees it as a leader; the backend advances the road itself (`road.act(); road.step(dt)`), never
through `env.step` (no rewards, no rendering: see docs/design.md section 10).

highway-env's y axis points down the screen. The world frame here is right-handed (geometry.py), so every position
crosses the boundary as (x, -y) and every heading as -heading. Drawn that way, the world looks as highway-env draws
its screen, and its roundabout turns counter-clockwise (right-hand traffic).

Traffic is highway-env's IDM/MOBIL (`_Traffic`) with these changes, each needed for the expert, which drives at
walking pace and yields to everyone, to finish its routes: it brakes for the ego wherever the ego reaches into its
path (not only as a leader on its lane), gives way at a junction's entry rather than inside, never reverses, and
collides with the ego only. The backend also adds traffic behind the ego and at the scenario's entries, every
second, and removes traffic far away.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass, replace

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0, merge-v0, roundabout-v0, intersection-v0)
import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from ..geometry import wrap_angle
from ..roadmap import Lane, RoadMap
from promptdrive.common.definitions import COMMANDS, STANDING_SPEED
from ..routes import Route, RoutePiece
from ..towns import TownSpec
from ..vehicle_model import EGO_LENGTH, EGO_WIDTH
from ..world import Actor, EgoState
from .base import DENSITIES, Backend

LANE_SAMPLING = 1.0  # [m] between polyline points of a sampled lane
CONNECTOR_SAMPLING = 0.25  # [m] along a connector curve (the route resamples it to 1 m)
CAR_HEIGHT = 1.5  # [m] highway-env boxes are flat; heights for the sensors
STATIC_HEIGHT = 1.0  # [m]
NETWORK_SEED = 0  # the reset whose road network is the town's map (the geometry does not depend on it)

START_CLEARANCE = 10.0  # [m] traffic this close to the ego's start is removed
REAR_CLEARANCE = 80.0  # [m] free behind the ego in its own lane, at the start and for spawns: IDM stops in time
REAR_CORRIDOR = 2.5  # [m] half-width of "its own lane" for that rule
SPAWN_CLEARANCE = 20.0  # [m] a new vehicle keeps this far from every other one
SPAWN_PERIOD = 1.0  # [s] how often traffic enters and far traffic leaves (highway-env's own policy period)
CULL_DISTANCE = 300.0  # [m] traffic farther than this from the ego leaves the simulation
EGO_LOOKAHEAD_MIN = 20.0  # [m] traffic brakes for the ego within max(this, EGO_LOOKAHEAD_TIME * speed) ahead
EGO_LOOKAHEAD_TIME = 4.0  # [s]
EGO_PREDICTION = (0.5, 1.0, 1.5, 2.0)  # [s] where the ego will be at constant velocity, also kept clear
ARC_SAMPLING = 1.0  # [m] along a vehicle's predicted path when looking for the ego in it
ARC_MIN_SPEED = 1.0  # [m/s] below this highway-env's steering is meaningless (it divides by the speed)
EGO_CORRIDOR_MARGIN = 0.5  # [m] beyond a vehicle's half-width (from its lane's centre) where the ego is in its path
EGO_STANDING_MARGIN = 0.2  # [m] the same for a standing ego, which traffic may pass closely: the expert, yielding,
# sometimes stops with a corner in the path of the car it yields to, and both would wait forever
JUNCTION_MARGIN = 20.0  # [m] a route extends at least this far before and after its junction or merge

HIGHWAY_START = (250.0, 750.0)  # [m] range of the route start along the motorway (room for traffic behind)
HIGHWAY_END_MARGIN = 50.0  # [m] a route ends this far before the motorway's end
HIGHWAY_FILL_BEHIND = (20.0, 200.0)  # [m] range behind the ego where the backend adds traffic at the start
HIGHWAY_ENTRY_BEHIND = 150.0  # [m] where new traffic enters behind the ego later
MERGE_CHANGE = (15.0, 45.0)  # [m] along the parallel stretch b->c where the ego moves onto the main road
RING_JOIN = 3.0  # [m] along the ring where a roundabout connector meets it
RING = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")  # roundabout nodes, in driving order (counter-clockwise)
ARMS = ("s", "e", "n", "w")
ROUNDABOUT_EXIT_COMMANDS = ("right", "straight", "left")  # the first, second and third exit after the entry
INTERSECTION_TURNS = {"right": -1, "left": 1, "straight": 2}  # exit arm = (entry arm + offset) % 4

# Traffic per density: vehicles highway-env places at reset (where its config has a count), vehicles the backend
# adds at reset, and the chance per second that a vehicle enters at one of the scenario's entry points.
HIGHWAY_COUNT = {"low": 10, "medium": 20, "high": 35}
INTERSECTION_COUNT = {"low": 6, "medium": 10, "high": 14}
FILL_COUNT = {"low": 2, "medium": 4, "high": 8}
ENTRY_RATE = {"low": 0.2, "medium": 0.4, "high": 0.6}  # [1/s]

ENV_CONFIG = {
    "simulation_frequency": 20,  # [Hz] only intersection-v0's reset simulates with it
    "policy_frequency": 20,  # [Hz]
    "other_vehicles_type": f"{__name__}._Traffic",
    # Not the v1.12 search of leaders on connected segments: IDM then measures the gap along the current lane,
    # and on the roundabout a vehicle ahead on the exit road looks a metre away (full braking, then reversing).
    "neighbour_vehicles_connected_lanes": False,
}
# highway-env 1.12's IDMVehicle parameters. intersection-v0's reset overwrites three of them on the traffic class;
# `_reset` moves its values onto that route's vehicles and restores the class, so that no route depends on what
# ran before it in the process.
IDM_PARAMETERS = {"DISTANCE_WANTED": 10.0, "COMFORT_ACC_MAX": 3.0, "COMFORT_ACC_MIN": -5.0}


def _in_crossing(index: tuple[str, str, int]) -> bool:
    """On one of intersection-v0's lanes through the crossing (inner right -> inner left node)."""
    return index[0].startswith("ir") and index[1].startswith("il")


def _is_junction_lane(index: tuple[str, str, int]) -> bool:
    """In intersection-v0's crossing or on roundabout-v0's ring (node names are unique to each scenario)."""
    return _in_crossing(index) or (index[0] in RING and index[1] in RING)


def _to_world(p: np.ndarray) -> np.ndarray:
    """highway-env (x, y-down) points -> world (x, y-up); the same map goes back."""
    return np.asarray(p, dtype=np.float64) * (1.0, -1.0)


class _Placed(Vehicle):
    """A vehicle inside highway-env whose motion comes from outside (the runner, a scenario's script): it takes the
    pose set for this tick as the others make their moves, and traffic reacts to it."""

    def __init__(self, road, position, heading: float, speed: float):
        super().__init__(road, position, heading, speed)
        self.next_pose: tuple[np.ndarray, float, float] | None = None

    def act(self, action=None) -> None:
        """Driven from outside."""

    def step(self, dt: float) -> None:
        if self.next_pose is not None:
            self.position, self.heading, self.speed = self.next_pose
            self.next_pose = None
        self.on_state_update()


class _Ego(_Placed):
    """The runner's ego inside highway-env."""

    LENGTH = EGO_LENGTH
    WIDTH = EGO_WIDTH

    def __init__(self, road, position, heading: float, speed: float):
        super().__init__(road, position, heading, speed)
        self.target_speed = speed  # MOBIL asks what the ego wants when others consider cutting in front of it

    def step(self, dt: float) -> None:
        super().step(dt)
        self.target_speed = self.speed

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list, list]:
        """No prediction, so intersection-v0's RegulatedRoad leaves the ego out of its right-of-way rule.

        That rule stops a lower-priority car for as long as a conflict with the ego is predicted, and with an ego
        that waits for that car (the expert yields) both wait forever. _Traffic brakes for the ego instead.
        """
        return [], []


class _Scripted(_Placed):
    """A scenario vehicle (collector.scenarios) inside highway-env, its box the script's."""

    def __init__(self, road, actor: Actor):
        super().__init__(road, _to_world([actor.x, actor.y]), -actor.yaw, actor.speed)
        self.LENGTH, self.WIDTH = actor.length, actor.width
        # intersection-v0 reads every vehicle's route each step and clears those whose route is None: a scripted
        # vehicle has none of highway-env's, and stays until its script ends.
        self.route: list = []


class _Traffic(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle that also brakes for the ego wherever the ego reaches into its path.

    Plain IDM only follows a leader whose centre is on its own lane, so it drives into an ego that crosses its lane,
    merges into it or stands across a lane boundary.
    """

    ego: _Ego | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # Collisions are checked against the ego only (as highway-env's highway-fast-v0 does): highway-env's
        # traffic sometimes collides at the intersection, and its crashed cars stay forever, blocking the crossing.
        self.check_collisions = False

    def act(self, action=None) -> None:
        if getattr(self, "is_yielding", False) and _in_crossing(self.lane_index):
            # Clear the crossing rather than stop in it: intersection-v0's RegulatedRoad stops a car wherever it
            # predicts a conflict, and a car stopped in the crossing can block the one it yields to for good.
            self.target_speed = self.lane.speed_limit
        super().act(action)
        if self.crashed or self.ego is None:
            return
        gap = self._ego_gap()
        if gap is not None:
            free = self.acceleration(self, front_vehicle=None)
            follow = free - self.COMFORT_ACC_MAX * (self.desired_gap(self, self.ego) / max(gap, 0.1)) ** 2
            accel = min(self.action["acceleration"], follow)
            self.action["acceleration"] = float(np.clip(accel, -self.ACC_MAX, self.ACC_MAX))

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)  # IDM keeps braking below a jam gap; highway-env would let it reverse

    def _ego_gap(self) -> float | None:
        """Distance along its path (IDM's centre-to-centre convention) to the ego, when the ego's box now or within
        EGO_PREDICTION (at constant velocity) reaches into that path ahead of its front bumper."""
        ego = self.ego
        reach = max(EGO_LOOKAHEAD_MIN, EGO_LOOKAHEAD_TIME * self.speed)
        if np.linalg.norm(ego.position - self.position) > reach + EGO_PREDICTION[-1] * ego.speed + ego.LENGTH:
            return None
        # Where the ego will be matters only when it is ahead (predicted straight on along a bend, a follower would
        # show up in its leader's path), and not to a car already in the crossing, which clears it rather than stop
        # in the ego's way.
        predict = (np.dot(ego.position - self.position, self.direction) > 0.0
                   and not _in_crossing(self.lane_index))
        times = (0.0, *EGO_PREDICTION) if predict else (0.0,)
        points = np.concatenate([ego.polygon()[:4] + t * ego.velocity for t in times])
        # An ego beside it is not ahead: braking would not help, and it deadlocks merges.
        ahead = [d for d in self._path_distances(points, reach) if self.LENGTH / 2 < d < reach]
        return min(ahead) + ego.LENGTH / 2 if ahead else None

    def _path_distances(self, points: np.ndarray, reach: float) -> list[float]:
        """Distances along its path to the points that lie in it, the path being its lane, the lane it changes to,
        the gap highway-env's vehicles steer across where the next lane of their route starts off the end of this
        one (the roundabout's inner lane to an exit), that next lane, and the arc its steering drives now."""
        standing = self.ego.speed < STANDING_SPEED
        half = self.WIDTH / 2 + (EGO_STANDING_MARGIN if standing else EGO_CORRIDOR_MARGIN)
        net = self.road.network
        out = []
        for index in dict.fromkeys([self.lane_index, self.target_lane_index]):
            lane = net.get_lane(index)
            s_self = lane.local_coordinates(self.position)[0]
            out += [s - s_self for s, lat in map(lane.local_coordinates, points)
                    if abs(lat) < half and 0.0 <= s <= lane.length + self.LENGTH]
        target = net.get_lane(self.target_lane_index)
        _, end, k = self.target_lane_index
        planned = next((r for r in self.route or [] if r[0] == end), None)
        if planned is not None:
            count = len(net.graph[planned[0]][planned[1]])
            nxt = net.get_lane((planned[0], planned[1], planned[2] if planned[2] is not None else min(k, count - 1)))
            remaining = target.length - target.local_coordinates(self.position)[0]
            a, b = target.position(target.length, 0.0), nxt.position(0.0, 0.0)
            jump = float(np.linalg.norm(b - a))
            ahead = []
            if jump > ARC_SAMPLING:
                t = np.clip((points - a) @ (b - a) / jump**2, 0.0, 1.0)
                inside = np.linalg.norm(a + t[:, None] * (b - a) - points, axis=1) < half
                ahead += list(remaining + t[inside] * jump)
            ahead += [remaining + jump + s for s, lat in map(nxt.local_coordinates, points)
                      if abs(lat) < half and 0.0 <= s <= nxt.length]
            entering = _is_junction_lane(planned) and not _is_junction_lane(self.target_lane_index)
            if ahead and entering and remaining > self.LENGTH / 2:
                ahead = [remaining]  # give way at the entry rather than stop inside, where it may block the ego
            out += ahead
        if self.speed > ARC_MIN_SPEED:
            u = np.arange(0.0, reach + ARC_SAMPLING, ARC_SAMPLING)
            near = (np.linalg.norm(self._steering_arc(u)[:, None, :] - points[None, :, :], axis=2) < half).any(axis=1)
            out += list(u[near])
        return out

    def _steering_arc(self, u: np.ndarray) -> np.ndarray:
        """Positions after driving distances `u` at the current steering (highway-env's bicycle model)."""
        beta = math.atan(0.5 * math.tan(self.action["steering"]))
        k = 2.0 * math.sin(beta) / self.LENGTH  # [1/m] curvature of the centre's path
        h = self.heading
        if abs(k) < 1e-6:
            return self.position + u[:, None] * np.array([math.cos(h), math.sin(h)])
        theta = h + k * u
        return self.position + np.stack([np.sin(theta) - math.sin(h), math.cos(h) - np.cos(theta)], axis=1) / k


def _lane_id(index: tuple[str, str, int]) -> str:
    return f"{index[0]}:{index[1]}:{index[2]}"


def _sample_lane(lane: AbstractLane, s0: float = 0.0, s1: float | None = None) -> np.ndarray:
    """(K, 2) highway-env points along the lane centre from s0 to s1, about LANE_SAMPLING apart."""
    s1 = lane.length if s1 is None else s1
    n = max(1, math.ceil((s1 - s0) / LANE_SAMPLING))
    s = np.linspace(s0, s1, n + 1)
    return np.array([lane.position(v, 0.0) for v in s])


def _connector(lane_a: AbstractLane, s_a: float, lane_b: AbstractLane, s_b: float) -> np.ndarray:
    """Cubic Hermite curve from lane_a at s_a to lane_b at s_b, tangent to both: bridges highway-env's roundabout,
    whose entries and exits end 2 m off the ring at an angle."""
    p0, p1 = lane_a.position(s_a, 0.0), lane_b.position(s_b, 0.0)
    chord = float(np.linalg.norm(p1 - p0))
    m0 = chord * np.array([math.cos(lane_a.heading_at(s_a)), math.sin(lane_a.heading_at(s_a))])
    m1 = chord * np.array([math.cos(lane_b.heading_at(s_b)), math.sin(lane_b.heading_at(s_b))])
    t = np.linspace(0.0, 1.0, max(2, math.ceil(chord / CONNECTOR_SAMPLING) + 1))[:, None]
    t2, t3 = t * t, t * t * t
    return (2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + t) * m0 + (-2 * t3 + 3 * t2) * p1 + (t3 - t2) * m1


@dataclass
class _Segment:
    """A stretch of a planned path in highway-env coordinates, before it is cut to the route's length."""

    points: np.ndarray  # (K, 2) [m]
    width: float  # [m]
    speed_limit: float  # [m/s]
    edges: list[str]  # the highway-env lanes it runs along (none for a lane change)
    in_junction: bool = False
    command: int = COMMANDS["follow_lane"]


def _segment(points: np.ndarray, lane: AbstractLane, edges: list[str], in_junction: bool = False,
             command: str = "follow_lane") -> _Segment:
    return _Segment(np.asarray(points, dtype=np.float64), float(lane.width_at(0.0)), float(lane.speed_limit), edges,
                    in_junction, COMMANDS[command])


# --- the scenarios: road geometry, routes and traffic entry points per highway-env environment --------------------

def _ring_lane(net: RoadNetwork, node: str, lane: int = 1) -> tuple[tuple[str, str, int], AbstractLane]:
    """The ring lane leaving `node` (lane 1 is the outer one)."""
    nxt = RING[(RING.index(node) + 1) % len(RING)]
    return (node, nxt, lane), net.get_lane((node, nxt, lane))


def _ring_lane_into(net: RoadNetwork, node: str, lane: int = 1) -> tuple[tuple[str, str, int], AbstractLane]:
    """The ring lane arriving at `node`."""
    prev = RING[(RING.index(node) - 1) % len(RING)]
    return (prev, node, lane), net.get_lane((prev, node, lane))


def _roundabout_connectors(net: RoadNetwork) -> dict[str, np.ndarray]:
    """Entry and exit connectors of every arm, by lane id (they join the outer ring lane)."""
    out = {}
    for arm in ARMS:
        entry_idx = (f"{arm}es", f"{arm}e", 0)
        ring_idx, ring = _ring_lane(net, f"{arm}e")
        entry = net.get_lane(entry_idx)
        out[f"{_lane_id(entry_idx)}>{_lane_id(ring_idx)}"] = _connector(entry, entry.length, ring, RING_JOIN)
        into_idx, into = _ring_lane_into(net, f"{arm}x")
        exit_idx = (f"{arm}x", f"{arm}xs", 0)
        out[f"{_lane_id(into_idx)}>{_lane_id(exit_idx)}"] = _connector(into, into.length - RING_JOIN,
                                                                     net.get_lane(exit_idx), 0.0)
    return out


def _highway_path(net: RoadNetwork, rng: np.random.Generator, length_m: float) -> list[_Segment]:
    """Along one lane of the motorway."""
    lanes = net.graph["0"]["1"]
    k = int(rng.integers(len(lanes)))
    x0 = float(rng.uniform(*HIGHWAY_START))
    x1 = min(x0 + length_m, lanes[k].length - HIGHWAY_END_MARGIN)
    return [_segment(_sample_lane(lanes[k], x0, x1), lanes[k], [f"0:1:{k}"])]


def _merge_path(net: RoadNetwork) -> tuple[list[_Segment], tuple[float, float]]:
    """Ramp, converging ramp, the parallel lane, a change left onto the main road, the main road to its end."""
    ramp, converge, parallel, main, after = (net.get_lane(i) for i in (
        ("j", "k", 0), ("k", "b", 0), ("b", "c", 2), ("b", "c", 1), ("c", "d", 1)))
    a, b = MERGE_CHANGE
    s = np.linspace(a, b, math.ceil((b - a) / LANE_SAMPLING) + 1)
    u = ((s - a) / (b - a))[:, None]
    w = 3 * u**2 - 2 * u**3  # smoothstep from the parallel lane's centre to the main lane's
    change = (1 - w) * np.array([parallel.position(v, 0.0) for v in s]) + w * np.array(
        [main.position(v, 0.0) for v in s])
    segments = [
        _segment(_sample_lane(ramp), ramp, ["j:k:0"]),
        _segment(_sample_lane(converge), converge, ["k:b:0"]),
        _segment(_sample_lane(parallel, 0.0, a), parallel, ["b:c:2"]),
        _segment(change, main, [], command="change_lane_left"),
        _segment(_sample_lane(main, b), main, ["b:c:1"]),
        _segment(_sample_lane(after), after, ["c:d:1"]),
    ]
    return segments, _span(segments, 3)


def _roundabout_path(net: RoadNetwork, rng: np.random.Generator) -> tuple[list[_Segment], tuple[float, float]]:
    """An arm's entry, the outer ring lane to one of the next three exits, and that exit's road."""
    arm, turn = int(rng.integers(len(ARMS))), int(rng.integers(len(ROUNDABOUT_EXIT_COMMANDS)))
    entry, exit_ = ARMS[arm], ARMS[(arm + turn + 1) % len(ARMS)]
    road_in, bend_in = (f"{entry}er", f"{entry}es", 0), (f"{entry}es", f"{entry}e", 0)
    bend_out, road_out = (f"{exit_}x", f"{exit_}xs", 0), (f"{exit_}xs", f"{exit_}xr", 0)
    ring = [_ring_lane(net, f"{entry}e")]
    while ring[-1][0][1] != f"{exit_}x":
        ring.append(_ring_lane(net, ring[-1][0][1]))

    # One junction piece: entry connector, the ring lanes less what the connectors take off their ends, exit connector.
    connectors = _roundabout_connectors(net)
    parts = [connectors[f"{_lane_id(bend_in)}>{_lane_id(ring[0][0])}"]]
    for k, (_, lane) in enumerate(ring):
        parts.append(_sample_lane(lane, RING_JOIN if k == 0 else 0.0,
                                  lane.length - RING_JOIN if k == len(ring) - 1 else lane.length))
    parts.append(connectors[f"{_lane_id(ring[-1][0])}>{_lane_id(bend_out)}"])
    g = net.get_lane
    segments = [
        _segment(_sample_lane(g(road_in)), g(road_in), [_lane_id(road_in)]),
        _segment(_sample_lane(g(bend_in)), g(bend_in), [_lane_id(bend_in)]),
        _segment(np.concatenate(parts), ring[0][1], [_lane_id(i) for i, _ in ring], in_junction=True,
                 command=ROUNDABOUT_EXIT_COMMANDS[turn]),
        _segment(_sample_lane(g(bend_out)), g(bend_out), [_lane_id(bend_out)]),
        _segment(_sample_lane(g(road_out)), g(road_out), [_lane_id(road_out)]),
    ]
    return segments, _span(segments, 2)


def _intersection_path(net: RoadNetwork, rng: np.random.Generator) -> tuple[list[_Segment], tuple[float, float]]:
    """An arm's approach, one turn through the crossing, the exit road."""
    arm = int(rng.integers(4))
    command = sorted(INTERSECTION_TURNS)[int(rng.integers(len(INTERSECTION_TURNS)))]
    out = (arm + INTERSECTION_TURNS[command]) % 4
    approach, turn, leave = (f"o{arm}", f"ir{arm}", 0), (f"ir{arm}", f"il{out}", 0), (f"il{out}", f"o{out}", 0)
    g = net.get_lane
    segments = [
        _segment(_sample_lane(g(approach)), g(approach), [_lane_id(approach)]),
        _segment(_sample_lane(g(turn)), g(turn), [_lane_id(turn)], True, command),
        _segment(_sample_lane(g(leave)), g(leave), [_lane_id(leave)]),
    ]
    return segments, _span(segments, 1)


def _arc_starts(segments: list[_Segment]) -> np.ndarray:
    """[m] arc length along the path at the start of each segment, and at the end of the last one."""
    lengths = [float(np.linalg.norm(np.diff(s.points, axis=0), axis=1).sum()) for s in segments]
    return np.concatenate([[0.0], np.cumsum(lengths)])


def _span(segments: list[_Segment], k: int) -> tuple[float, float]:
    """[m] where segment k (the junction or the merge, which a route must contain) begins and ends along the path."""
    arc = _arc_starts(segments)
    return float(arc[k]), float(arc[k + 1])


def _window(total: float, must: tuple[float, float], length_m: float, rng: np.random.Generator) -> tuple[float, float]:
    """[m] a stretch of `length_m` (at most the whole path) that contains `must` with JUNCTION_MARGIN on both sides."""
    length = min(length_m, total)
    lo = max(0.0, must[1] + JUNCTION_MARGIN - length)
    hi = min(total - length, must[0] - JUNCTION_MARGIN)
    if lo <= hi:
        s0 = float(rng.uniform(lo, hi))
    else:  # too short for both margins: centre the junction
        s0 = float(np.clip(0.5 * (must[0] + must[1] - length), 0.0, total - length))
    return s0, s0 + length


def _cut(segments: list[_Segment], s0: float, s1: float) -> list[_Segment]:
    """The parts of the path's segments between its arc lengths s0 and s1."""
    out = []
    for seg, start in zip(segments, _arc_starts(segments)):
        arc = start + np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(seg.points, axis=0), axis=1))])
        lo, hi = max(s0, arc[0]), min(s1, arc[-1])
        if hi - lo < 1e-6:
            continue
        ends = np.array([[np.interp(v, arc, seg.points[:, 0]), np.interp(v, arc, seg.points[:, 1])] for v in (lo, hi)])
        inner = seg.points[(arc > lo) & (arc < hi)]
        out.append(replace(seg, points=np.vstack([ends[:1], inner, ends[1:]])))
    return out


# --- the scenarios' table: what differs between the highway-env environments ------------------------------------

def _windowed(path: Callable) -> Callable:
    """A path through a junction or merge, (net, rng) -> (segments, its span), cut to a window of the route's
    length around that span."""
    def route(net: RoadNetwork, rng: np.random.Generator, length_m: float) -> list[_Segment]:
        full, must = path(net, rng)
        return _cut(full, *_window(float(_arc_starts(full)[-1]), must, length_m, rng))
    return route


def _highway_entry(net: RoadNetwork, rng: np.random.Generator, ego: _Ego, initial: bool):
    # Behind the ego: highway-env lays its own traffic out ahead of it.
    behind = rng.uniform(*HIGHWAY_FILL_BEHIND) if initial else HIGHWAY_ENTRY_BEHIND
    index = ("0", "1", int(rng.integers(len(net.graph["0"]["1"]))))
    return index, ego.position[0] - behind, None


def _merge_entry(net: RoadNetwork, rng: np.random.Generator, ego: _Ego, initial: bool):
    start, end = (("a", "b"), ("b", "c"), ("c", "d"))[int(rng.integers(3))] if initial else ("a", "b")
    index = (start, end, int(rng.integers(2)))  # one of the two main-road lanes
    s = rng.uniform(0.0, net.get_lane(index).length) if initial else 0.0
    return index, s, "d"


def _roundabout_entry(net: RoadNetwork, rng: np.random.Generator, ego: _Ego, initial: bool):
    if initial:
        index = _ring_lane(net, RING[int(rng.integers(len(RING)))], int(rng.integers(2)))[0]
        s = rng.uniform(0.0, net.get_lane(index).length)
    else:
        arm = ARMS[int(rng.integers(len(ARMS)))]
        index, s = (f"{arm}er", f"{arm}es", 0), 0.0
    return index, s, f"{ARMS[int(rng.integers(len(ARMS)))]}xr"


def _roundabout_lanes(net: RoadNetwork) -> list[Lane]:
    """The connectors between the arms and the ring, which highway-env's network leaves out."""
    width, limit = AbstractLane.DEFAULT_WIDTH, float(_ring_lane(net, "se")[1].speed_limit)
    return [Lane(k, _to_world(pts), width, limit, True) for k, pts in _roundabout_connectors(net).items()]


@dataclass(frozen=True)
class _Scenario:
    """One highway-env environment: how its routes are planned and its traffic is laid out and enters."""

    env_id: str
    route: Callable  # (net, rng, length_m) -> the route's segments
    reset_config: Callable[[str], dict] = lambda density: {}  # env config for the reset, by density
    # (net, rng, ego, initial) -> (lane index, s, destination or None) of a new vehicle; None: the environment
    # spawns its own traffic, at reset (its config counts it) and every SPAWN_PERIOD (see `step`)
    entry: Callable | None = None
    speeds: tuple[float, float] | None = None  # [m/s] of new traffic
    keeps_layout: bool = False  # reset's traffic is moved with the ego to the route's start
    extra_lanes: Callable[[RoadNetwork], list[Lane]] = lambda net: []  # roadmap lanes its network leaves out


SCENARIOS = {s.env_id: s for s in (
    _Scenario("highway-v0", _highway_path,
              reset_config=lambda density: {"vehicles_count": HIGHWAY_COUNT[density], "vehicles_density": 1.0},
              entry=_highway_entry, speeds=(20.0, 26.0), keeps_layout=True),
    _Scenario("merge-v0", _windowed(lambda net, rng: _merge_path(net)), entry=_merge_entry, speeds=(16.0, 20.0)),
    _Scenario("roundabout-v0", _windowed(_roundabout_path), entry=_roundabout_entry, speeds=(8.0, 12.0),
              extra_lanes=_roundabout_lanes),
    _Scenario("intersection-v0", _windowed(_intersection_path),
              reset_config=lambda density: {"initial_vehicle_count": INTERSECTION_COUNT[density],
                                            "spawn_probability": ENTRY_RATE[density]}),
)}


# --- the backend ------------------------------------------------------------------------------------------------

_NETWORKS: dict[str, RoadNetwork] = {}
_ROADMAPS: dict[str, RoadMap] = {}


def _reset(env: gym.Env, seed: int) -> dict[str, float]:
    """Reset the environment; returns the IDM parameters its reset chose for its traffic."""
    for key, value in IDM_PARAMETERS.items():
        setattr(_Traffic, key, value)
    env.reset(seed=seed)
    tuned = {key: getattr(_Traffic, key) for key in IDM_PARAMETERS}
    for key, value in IDM_PARAMETERS.items():
        setattr(_Traffic, key, value)
    return tuned


def _make_env(env_id: str) -> gym.Env:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # gymnasium: "merge-v0 is out of date"
        return gym.make(env_id, config=dict(ENV_CONFIG)).unwrapped


def _network(town: TownSpec) -> RoadNetwork:
    """The town's road network, from its own environment so that building it never disturbs a running route."""
    env_id = _scenario(town).env_id
    if env_id not in _NETWORKS:
        env = _make_env(env_id)
        _reset(env, NETWORK_SEED)
        _NETWORKS[env_id] = env.road.network
        env.close()
    return _NETWORKS[env_id]


def _scenario(town: TownSpec) -> _Scenario:
    env_id = town.params.get("env", "")
    if env_id not in SCENARIOS:
        raise ValueError(f"town {town.id}: unsupported highway-env environment {env_id!r}")
    return SCENARIOS[env_id]


class HighwayBackend(Backend):
    name = "highway"
    dt = 0.05  # [s]

    def __init__(self) -> None:
        self._envs: dict[str, gym.Env] = {}
        self._env: gym.Env | None = None
        self._scenario: _Scenario | None = None
        self._ego: _Ego | None = None
        self._ids: dict[RoadObject, str] = {}
        self._scripted: dict[str, _Scripted] = {}  # scenario vehicles by id
        self._density = "medium"
        self._idm = dict(IDM_PARAMETERS)
        self._tick = 0

    # --- static: map and routes -------------------------------------------------------------------------------

    def prepare(self, town: TownSpec) -> None:
        """Nothing to build: highway-env makes its roads in memory."""
        _scenario(town)

    def roadmap(self, town: TownSpec) -> RoadMap:
        if town.id not in _ROADMAPS:
            net = _network(town)
            # highway-env numbers an edge's lanes from the left; the roadmap from the right (docs/design.md).
            lanes = [
                Lane(_lane_id(idx), _to_world(_sample_lane(lane)), float(lane.width_at(0.0)), float(lane.speed_limit),
                     _is_junction_lane(idx), index=len(net.graph[idx[0]][idx[1]]) - 1 - idx[2],
                     count=len(net.graph[idx[0]][idx[1]]))
                for idx, lane in net.lanes_dict().items()
            ]
            lanes += _scenario(town).extra_lanes(net)
            _ROADMAPS[town.id] = RoadMap(town.id, lanes)
        return _ROADMAPS[town.id]

    def sample_route(self, town: TownSpec, index: int, seed: int, length_m: float) -> Route:
        segments = _scenario(town).route(_network(town), np.random.default_rng(seed), length_m)
        edges = list(dict.fromkeys(e for seg in segments for e in seg.edges))
        pieces = [RoutePiece(_to_world(s.points), s.width, s.speed_limit, s.in_junction, s.command) for s in segments]
        return Route.from_pieces(index, town.id, seed, edges, pieces)

    # --- dynamic: one route -------------------------------------------------------------------------------------

    def start_route(self, town: TownSpec, route: Route, seed: int, density: str) -> EgoState:
        if density not in DENSITIES:
            raise ValueError(f"unknown density {density!r}: expected one of {', '.join(DENSITIES)}")
        scenario = _scenario(town)
        env_id = scenario.env_id
        if env_id not in self._envs:
            self._envs[env_id] = _make_env(env_id)
        env = self._env = self._envs[env_id]
        self._scenario, self._density = scenario, density
        env.configure({**ENV_CONFIG, **scenario.reset_config(density)})
        self._idm = _reset(env, seed % 2**31)
        road = env.road
        placed = env.vehicle  # highway-env's own ego: its traffic was laid out around it
        road.vehicles.remove(placed)

        x, y = route.dense[0]
        d = route.dense[1] - route.dense[0]
        yaw = math.atan2(d[1], d[0])
        self._ego = _Ego(road, _to_world([x, y]), -yaw, 0.0)
        road.vehicles.insert(0, self._ego)
        env.controlled_vehicles = [self._ego]  # intersection-v0 clears every uncontrolled vehicle without a route
        if scenario.keeps_layout:
            # Keep highway-env's layout (traffic ahead of its ego) around the route's start.
            shift = np.array([self._ego.position[0] - placed.position[0], 0.0])
            for v in road.vehicles[1:]:
                v.position = v.position + shift
        road.vehicles = [v for v in road.vehicles
                         if v is self._ego or not self._too_close_to_ego(v.position, v.heading)]
        self._ids, self._tick, self._scripted = {}, 0, {}
        self._cull()
        if scenario.entry is not None:  # an environment that spawns its own traffic counted it in its config
            for _ in range(FILL_COUNT[density]):
                self._spawn(initial=True)
        self._register()
        return EgoState(float(x), float(y), yaw, 0.0)

    def mirror(self, scripted: list[Actor]) -> None:
        road = self._env.road
        wanted = {a.id: a for a in scripted if a.cls in ("car", "truck", "bus")}
        for aid in list(self._scripted):
            if aid not in wanted:
                obj = self._scripted.pop(aid)
                if obj in road.vehicles:
                    road.vehicles.remove(obj)
        for aid, a in wanted.items():
            obj = self._scripted.get(aid)
            if obj is None or obj not in road.vehicles:
                obj = self._scripted[aid] = _Scripted(road, a)
                road.vehicles.append(obj)
                self._ids[obj] = aid
            obj.next_pose = (_to_world([a.x, a.y]), -a.yaw, a.speed)

    def step(self, ego: EgoState) -> None:
        # Traffic decides on the current state; the ego's new pose lands in the same road.step as their moves.
        self._ego.next_pose = (_to_world([ego.x, ego.y]), -ego.yaw, ego.speed)
        road = self._env.road
        road.act()
        road.step(self.dt)
        self._tick += 1
        if self._tick % round(SPAWN_PERIOD / self.dt) == 0:
            if self._scenario.entry is None:  # intersection-v0: its own spawns
                self._env._clear_vehicles()
                self._env._spawn_vehicle(spawn_probability=ENTRY_RATE[self._density])
            elif self._env.np_random.uniform() < ENTRY_RATE[self._density]:
                self._spawn(initial=False)
            self._cull()
            self._register()

    def actors(self, ego: EgoState, radius: float = 50.0) -> list[Actor]:
        road = self._env.road
        out = []
        for obj in road.vehicles + road.objects:
            if obj is self._ego or not obj.solid or isinstance(obj, _Scripted):
                continue
            x, y = float(obj.position[0]), -float(obj.position[1])
            if math.hypot(x - ego.x, y - ego.y) > radius:
                continue
            vehicle = isinstance(obj, Vehicle)
            out.append(Actor(
                id=self._ids[obj], cls="car" if vehicle else "static", x=x, y=y, yaw=wrap_angle(-float(obj.heading)),
                length=float(obj.LENGTH), width=float(obj.WIDTH), height=CAR_HEIGHT if vehicle else STATIC_HEIGHT,
                speed=float(obj.speed),
            ))
        return sorted(out, key=lambda a: a.id)

    def signal_states(self, route: Route, s: float) -> dict[int, str]:
        return {}  # highway-env has no traffic lights or stop signs

    @property
    def time(self) -> float:
        return self._tick * self.dt

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()
        self._env = self._ego = None

    # --- traffic ----------------------------------------------------------------------------------------------

    def _too_close_to_ego(self, position: np.ndarray, heading: float) -> bool:
        """Near the ego, or behind it in its lane closer than IDM needs to stop for a standing ego."""
        rel = position - self._ego.position
        if np.linalg.norm(rel) < START_CLEARANCE + max(self._ego.LENGTH, Vehicle.LENGTH) / 2:
            return True
        c, s = math.cos(self._ego.heading), math.sin(self._ego.heading)
        lon, lat = rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c
        aligned = abs(wrap_angle(heading - self._ego.heading)) < math.pi / 4
        return aligned and -REAR_CLEARANCE < lon < 0.0 and abs(lat) < REAR_CORRIDOR

    def _spawn(self, initial: bool) -> None:
        """One vehicle somewhere in the scene (`initial`) or at one of its entry points, if there is room.

        intersection-v0 spawns its own traffic (see `step`).
        """
        road, rng = self._env.road, self._env.np_random
        net = road.network
        index, s, destination = self._scenario.entry(net, rng, self._ego, initial)
        speed = float(rng.uniform(*self._scenario.speeds))
        lane = net.get_lane(index)
        position, heading = lane.position(s, 0.0), lane.heading_at(s)
        if s < 0.0 or self._too_close_to_ego(position, heading):
            return
        if any(np.linalg.norm(o.position - position) < SPAWN_CLEARANCE for o in road.vehicles + road.objects):
            return
        vehicle = _Traffic(road, position, heading, speed)
        if destination is not None:
            vehicle.plan_route_to(destination)
        vehicle.randomize_behavior()
        road.vehicles.append(vehicle)

    def _cull(self) -> None:
        road = self._env.road
        road.vehicles = [v for v in road.vehicles if np.linalg.norm(v.position - self._ego.position) <= CULL_DISTANCE]

    def _register(self) -> None:
        """Stable ids in order of appearance; every new traffic vehicle learns the route's IDM parameters and where
        the ego is."""
        road = self._env.road
        for obj in road.vehicles + road.objects:
            if obj is self._ego or obj in self._ids:
                continue
            self._ids[obj] = f"hw{len(self._ids)}"
            if isinstance(obj, _Traffic):
                for key, value in self._idm.items():
                    setattr(obj, key, value)
                obj.ego = self._ego
