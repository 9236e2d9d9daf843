"""SUMO through libsumo: urban towns from netgenerate, background cars, trucks, buses, bicycles and pedestrians.

A town is built once into the cache: the network, trip files per traffic density, and warm simulation states saved
at a few times. A route starts by loading one of those states (`traci.load --load-state`), which depends only on the
town, the density and the seed, so a worker that ran other routes before gives the same traffic (docs/design.md
section 10).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..geometry import resample_polyline, wrap_angle
from ..roadmap import Lane, RoadMap
from ..scenarios import is_scripted
from promptdrive.common.definitions import COMMANDS
from ..routes import DENSE_SPACING, Route, RoutePiece, Signal
from ..towns import SIGNAL_CYCLE_S, TownSpec, cache_root
from ..vehicle_model import EGO_HEIGHT, EGO_LENGTH, EGO_WIDTH
from ..world import Actor, EgoState
from .base import DENSITIES, Backend

os.environ.setdefault("LIBSUMO_AS_TRACI", "quiet")  # libsumo prints a pyarrow ABI notice otherwise; both work

TOWN_FORMAT = 7  # bump when the files built for a town change
WARM_TIMES = (120, 160, 200)  # [s] simulation times at which warm states are saved
TRIP_HORIZON = 1500.0  # [s] background trips depart until then
EGO_ID = "ego"
# Steady-state background road users per km of road, by density.
VEHICLES_PER_KM = {"low": 2.0, "medium": 4.0, "high": 7.0}
PEDESTRIANS_PER_KM = {"low": 1.5, "medium": 3.0, "high": 5.0}
# The simulation's cost grows with everyone in the town, the ego sees 50 m: big towns are capped.
MAX_VEHICLES = {"low": 20, "medium": 40, "high": 70}
MAX_PEDESTRIANS = {"low": 10, "medium": 20, "high": 35}
PEDESTRIAN_TRIP = 250.0  # [m] at most between a walk's start and end, so walkers spread over the town
# Background vehicle types: (type id = our class, SUMO vClass, length, width, height [m], max speed [m/s], share).
VEHICLE_TYPES = (
    ("car", "passenger", 4.5, 1.8, 1.5, 16.0, 0.75),
    ("truck", "truck", 7.5, 2.5, 3.2, 13.0, 0.07),
    ("bus", "bus", 12.0, 2.5, 3.2, 12.0, 0.03),
    ("motorcycle", "motorcycle", 2.2, 0.8, 1.5, 16.0, 0.05),
    ("bicycle", "bicycle", 1.6, 0.65, 1.7, 5.5, 0.10),
)
PEDESTRIAN_SIZE = (0.5, 0.5, 1.75)  # [m] length, width, height of the box a person is drawn and hit as
_SIZES = {**{t[0]: t[2:5] for t in VEHICLE_TYPES}, "pedestrian": PEDESTRIAN_SIZE}
POLE_SIZE = (0.3, 0.3, 3.0)  # [m] traffic-light pole or stop-sign post
SUMO_STEP = 0.1  # [s] background traffic moves at 10 Hz; the ego, the expert and the monitor tick at 20 Hz
SIM_ARGS = [
    "--step-length", str(SUMO_STEP),
    "--no-step-log", "true", "--no-warnings", "true", "--duration-log.disable", "true",
    "--collision.action", "none",  # the infraction monitor judges collisions; SUMO must not teleport anyone
    "--ignore-route-errors", "true",
    "--time-to-teleport", "120",
    # Lane changes take 3 s of continuous lateral motion instead of one step's 3.2 m jump, so every actor (and
    # what the camera and LiDAR see of it) moves continuously.
    "--lanechange.duration", "3",
]
ROUTE_START_OFFSET = 8.0  # [m] into the first edge
ROUTE_END_MARGIN = 6.0  # [m] short of the last edge's end (its stop line)
LANE_CHANGE_LENGTH = 25.0  # [m] over which the dense route shifts to the next lane
START_CLEARANCE = 15.0  # [m] around the ego's start kept free of background vehicles


# --- building a town ------------------------------------------------------------------------------------------

def _sumo_binary(name: str) -> str:
    import sumo

    return os.path.join(sumo.SUMO_HOME, "bin", name)


def _netgenerate_args(p: dict) -> list[str]:
    net = p["net"]
    if net == "grid":
        args = ["--grid", "--grid.number", str(p["number"]), "--grid.length", str(p["length"])]
    elif net == "spider":
        args = ["--spider", "--spider.arm-number", str(p["arms"]), "--spider.circle-number", str(p["circles"]),
                "--spider.space-radius", str(p["radius"]), "--spider.omit-center"]
    elif net == "rand":
        args = ["--rand", "--rand.iterations", str(p["iterations"]), "--rand.min-distance", str(p["min_distance"]),
                "--rand.max-distance", str(p["max_distance"]), "--rand.min-angle", "60", "--random-lanenumber"]
    else:
        raise ValueError(f"unknown netgenerate kind {net!r}")
    args += ["-L", str(p["lanes"]), "-S", str(p["speed"]), "-j", p["junctions"], "--seed", str(p["seed"]),
             "--no-turnarounds", "--sidewalks.guess", "--sidewalks.guess.max-speed", "30",
             "--sidewalks.guess.min-speed", "1", "--default.sidewalk-width", "2.0", "--crossings.guess",
             "--junctions.corner-detail", "5", "--tls.cycle.time", str(SIGNAL_CYCLE_S)]
    if p.get("tls"):
        args += ["--tls.guess", "--tls.guess.threshold", "50"]
    return args


def town_dir(town: TownSpec) -> Path:
    return cache_root() / "towns" / f"{town.id}-{town.digest}-f{TOWN_FORMAT}"


def build_town(town: TownSpec) -> Path:
    """Generate the town into the cache (atomically: a temporary folder renamed when complete)."""
    final = town_dir(town)
    if (final / "done").exists():
        return final
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{town.id}-", dir=final.parent))
    try:
        net = tmp / "town.net.xml"
        subprocess.run([_sumo_binary("netgenerate"), *_netgenerate_args(town.params), "-o", str(net)],
                       check=True, capture_output=True, text=True)
        import sumolib

        sumonet = sumolib.net.readNet(str(net))
        rng = np.random.default_rng(town.params["seed"])
        caps = _traffic_caps(sumonet)
        (tmp / "traffic.json").write_text(json.dumps(caps, indent=1, sort_keys=True) + "\n")
        for density in DENSITIES:
            trips = tmp / f"traffic-{density}.rou.xml"
            _write_trips(sumonet, trips, caps[density], rng)
            states = [str(tmp / f"state-{density}-{t}.xml.gz") for t in WARM_TIMES]
            subprocess.run(
                [_sumo_binary("sumo"), "-n", str(net), "-r", str(trips), *SIM_ARGS, *_traffic_args(tmp, density),
                 "--seed",
                 str(town.params["seed"]), "--save-state.times", ",".join(map(str, WARM_TIMES)),
                 "--save-state.files", ",".join(states), "--save-state.rng", "true", "--end",
                 str(WARM_TIMES[-1] + 1)],
                check=True, capture_output=True, text=True,
            )
        (tmp / "done").write_text(town.id + "\n")
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _traffic_caps(net) -> dict[str, dict[str, int]]:
    """Vehicles and pedestrians alive at once, per density: per km of lane, capped for big towns."""
    edges = [e for e in net.getEdges() if e.getFunction() == ""]
    lane_km = sum(e.getLength() * sum(1 for l in e.getLanes() if l.allows("passenger")) for e in edges) / 1000.0
    return {d: {"vehicles": max(4, int(min(VEHICLES_PER_KM[d] * lane_km, MAX_VEHICLES[d]))),
                "pedestrians": max(2, int(min(PEDESTRIANS_PER_KM[d] * lane_km, MAX_PEDESTRIANS[d])))}
            for d in DENSITIES}


def _write_trips(net, path: Path, caps: dict[str, int], rng: np.random.Generator) -> None:
    """Random background trips between edges that allow each class, departing over TRIP_HORIZON.

    More trips are written than the cap needs; SUMO's --max-num-vehicles holds the vehicle count at the cap."""
    edges = [e for e in net.getEdges() if e.getFunction() == ""]
    lines = ['<routes>']
    for tid, vclass, length, width, height, vmax, _ in VEHICLE_TYPES:
        lines.append(f'  <vType id="{tid}" vClass="{vclass}" length="{length}" width="{width}" height="{height}" '
                     f'maxSpeed="{vmax}" minGap="2.0" speedFactor="normc(1,0.1,0.8,1.2)"/>')
    lines.append(f'  <vType id="pedestrian" vClass="pedestrian" length="{PEDESTRIAN_SIZE[0]}" '
                 f'width="{PEDESTRIAN_SIZE[1]}" height="{PEDESTRIAN_SIZE[2]}"/>')
    lines.append(f'  <vType id="ego" vClass="passenger" length="{EGO_LENGTH}" width="{EGO_WIDTH}" '
                 f'height="{EGO_HEIGHT}"/>')
    shares = np.array([t[-1] for t in VEHICLE_TYPES])
    by_class = {t[0]: [e.getID() for e in edges if e.allows(t[1])] for t in VEHICLE_TYPES}
    walkable = [e for e in edges if e.allows("pedestrian")]
    centre = {e.getID(): np.mean(e.getShape(), axis=0) for e in walkable}
    (x0, y0), (x1, y1) = net.getBBoxXY()
    trip_time = 0.5 * math.hypot(x1 - x0, y1 - y0) / 8.0  # [s] half the diagonal at 8 m/s
    n_veh = int(1.5 * caps["vehicles"] * TRIP_HORIZON / trip_time)
    n_ped = int(caps["pedestrians"] * TRIP_HORIZON / (1.2 * PEDESTRIAN_TRIP / 1.3)) if walkable else 0
    events = []
    for k, t in enumerate(np.sort(rng.uniform(0, TRIP_HORIZON, n_veh))):
        tid = VEHICLE_TYPES[int(rng.choice(len(VEHICLE_TYPES), p=shares / shares.sum()))][0]
        a, b = rng.choice(by_class[tid], 2, replace=False)
        events.append((t, f'  <trip id="v{k}" type="{tid}" depart="{t:.2f}" from="{a}" to="{b}" '
                          f'departLane="best" departSpeed="max"/>'))
    for k, t in enumerate(np.sort(rng.uniform(0, TRIP_HORIZON, n_ped))):
        a = walkable[int(rng.integers(len(walkable)))].getID()
        near = [e.getID() for e in walkable if e.getID() != a
                and np.linalg.norm(centre[e.getID()] - centre[a]) < PEDESTRIAN_TRIP]
        if not near:
            continue
        b = near[int(rng.integers(len(near)))]
        events.append((t, f'  <person id="p{k}" type="pedestrian" depart="{t:.2f}"><walk from="{a}" to="{b}"/>'
                          f'</person>'))
    events.sort(key=lambda e: e[0])  # SUMO wants departures in order
    lines += [e[1] for e in events]
    lines.append('</routes>')
    path.write_text("\n".join(lines) + "\n")


def _traffic_args(folder: Path, density: str) -> list[str]:
    caps = json.loads((folder / "traffic.json").read_text())[density]
    return ["--max-num-vehicles", str(caps["vehicles"])]


# --- the static map and routes from the network ------------------------------------------------------------------

@lru_cache(maxsize=None)
def _load_net(net_path: str):
    import sumolib

    return sumolib.net.readNet(net_path, withInternal=True, withPedestrianConnections=True)


@lru_cache(maxsize=None)
def _roadmap(town_id: str, net_path: str) -> RoadMap:
    net = _load_net(net_path)
    lanes, sidewalks, crossings, props = [], [], [], []
    prop_signals: dict[str, tuple[str, int]] = {}
    for edge in net.getEdges(withInternal=True):
        func = edge.getFunction()
        driving = [l for l in edge.getLanes() if l.allows("passenger")]
        for lane in edge.getLanes():
            shape = np.array(lane.getShape(), dtype=np.float64)
            if len(shape) < 2:
                continue
            index = driving.index(lane) if lane in driving else 0
            item = Lane(lane.getID(), shape, lane.getWidth(), lane.getSpeed(), in_junction=(func == "internal"),
                        index=index, count=max(1, len(driving)))
            if func == "crossing":
                crossings.append(item)
            elif func in ("", "internal") and lane.allows("passenger"):
                lanes.append(item)
            elif func == "" and lane.allows("pedestrian"):
                sidewalks.append(item)
    # A pole at the right kerb of every approach to a signalised or stop-controlled junction.
    for edge in net.getEdges(withInternal=False):
        node = edge.getToNode()
        kind = node.getType()
        if not (kind.startswith("traffic_light") or kind in ("priority_stop", "allway_stop")):
            continue
        drive = [l for l in edge.getLanes() if l.allows("passenger")]
        if not drive or (kind == "priority_stop" and not _has_stop_link(drive[0])):
            continue
        shape = np.array(drive[0].getShape())
        end, before = shape[-1], shape[-2]
        d = (end - before) / max(np.linalg.norm(end - before), 1e-9)
        right = np.array([d[1], -d[0]])
        # Beyond the sidewalk (or 1.5 m off the kerb where there is none), a metre short of the stop line.
        kerb = sum(l.getWidth() for l in edge.getLanes()
                   if not l.allows("passenger") and l.getIndex() < drive[0].getIndex())
        pos = end - d * 1.0 + right * (drive[0].getWidth() / 2 + kerb + 1.5)
        cls_id = "tl_pole" if kind.startswith("traffic_light") else "stop_post"
        props.append(Actor(f"{cls_id}:{edge.getID()}", "static", float(pos[0]), float(pos[1]),
                           math.atan2(d[1], d[0]), *POLE_SIZE, 0.0))
        links = [c for c in drive[0].getOutgoing() if c.getTLSID()]
        if cls_id == "tl_pole" and links:
            straight = [c for c in links if c.getDirection() == "s"] or links
            prop_signals[props[-1].id] = (straight[0].getTLSID(), straight[0].getTLLinkIndex())
    areas = [np.array(n.getShape(), dtype=np.float64) for n in net.getNodes() if len(n.getShape()) >= 3]
    return RoadMap(town_id, lanes, sidewalks, crossings, props, areas, prop_signals)


def _has_stop_link(lane) -> bool:
    return any(c.getState() in ("s", "w") for c in lane.getOutgoing())


def _via_chain(net, conn) -> list:
    """Internal lanes a connection runs through, in order (an internal lane's own connection may have a via)."""
    chain = []
    via = conn.getViaLaneID()
    while via:
        lane = net.getLane(via)
        chain.append(lane)
        outgoing = lane.getOutgoing()
        via = outgoing[0].getViaLaneID() if outgoing else ""
    return chain


_DIRECTION_COMMAND = {"s": "straight", "l": "left", "L": "left", "r": "right", "R": "right"}


def _car_successors(edge) -> list:
    """Outgoing (edge, connections) a car may take, U-turns excluded, in a stable order."""
    out = []
    for to, conns in sorted(edge.getOutgoing().items(), key=lambda kv: kv[0].getID()):
        conns = [c for c in conns if c.getFromLane().allows("passenger") and c.getToLane().allows("passenger")
                 and c.getDirection() in _DIRECTION_COMMAND]
        if conns and to.getFunction() == "":
            out.append((to, conns))
    return out


def sample_sumo_route(town: TownSpec, net_path: str, index: int, seed: int, length_m: float) -> Route:
    net = _load_net(net_path)
    rng = np.random.default_rng([seed, int(town.digest, 16) % (2**31)])
    starts = [e for e in net.getEdges() if e.getFunction() == "" and e.allows("passenger") and e.getLength() > 30]
    starts.sort(key=lambda e: e.getID())
    for _attempt in range(200):
        edge = starts[int(rng.integers(len(starts)))]
        edges, total, seen = [edge], edge.getLength() - ROUTE_START_OFFSET, {edge.getID()}
        while total < length_m:
            succ = [(to, c) for to, c in _car_successors(edges[-1]) if to.getID() not in seen]
            if not succ:
                break
            to, conns = succ[int(rng.integers(len(succ)))]
            edges.append(to)
            seen.add(to.getID())
            total += to.getLength() + sum(l.getLength() for l in _via_chain(net, conns[0]))
        if total >= 0.6 * length_m and len(edges) >= 2:
            break
    else:
        raise RuntimeError(f"{town.id}: found no route of about {length_m:.0f} m")
    # Trim the last edge so that the route length is close to the request.
    excess = max(0.0, total - length_m)
    end_at = max(ROUTE_END_MARGIN + 5.0, edges[-1].getLength() - max(ROUTE_END_MARGIN, excess))
    return Route.from_pieces(index, town.id, seed, [e.getID() for e in edges],
                             _pieces(net, edges, ROUTE_START_OFFSET, end_at))


def _pieces(net, edges: list, start_offset: float, end_at: float) -> list[RoutePiece]:
    """Lane stretches and junction connectors of an edge sequence, with lane changes where a turn needs one."""
    pieces: list[RoutePiece] = []
    drive = [l for l in edges[0].getLanes() if l.allows("passenger")]
    lane_in = drive[0]  # start in the rightmost driving lane
    for k, edge in enumerate(edges):
        last = k == len(edges) - 1
        conn = None
        if not last:
            options = [c for to, cs in _car_successors(edge) if to is edges[k + 1] for c in cs]
            conn = min(options, key=lambda c: (abs(c.getFromLane().getIndex() - lane_in.getIndex()),
                                                c.getFromLane().getIndex()))
        lane_out = conn.getFromLane() if conn else lane_in
        a = resample_polyline(np.array(lane_in.getShape()), DENSE_SPACING)
        b = resample_polyline(np.array(lane_out.getShape()), DENSE_SPACING)
        n = min(len(a), len(b))
        lo = int(start_offset) if k == 0 else 0
        hi = min(n, int(end_at) + 1) if last else n
        if lane_out is lane_in:
            pieces.append(RoutePiece(a[lo:hi], lane_in.getWidth(), lane_in.getSpeed()))
        else:
            # Shift across smoothly in the middle of the edge, announced as a lane change.
            u0 = max(lo, min(n - 2, n // 2 - int(LANE_CHANGE_LENGTH / 2)))
            u1 = min(n - 1, u0 + int(LANE_CHANGE_LENGTH))
            w = np.clip((np.arange(n) - u0) / max(u1 - u0, 1), 0, 1)
            w = w * w * (3 - 2 * w)
            mixed = (1 - w[:, None]) * a[:n] + w[:, None] * b[:n]
            cmd = "change_lane_left" if lane_out.getIndex() > lane_in.getIndex() else "change_lane_right"
            pieces.append(RoutePiece(mixed[lo:u0], lane_in.getWidth(), lane_in.getSpeed()))
            pieces.append(RoutePiece(mixed[u0:u1], lane_in.getWidth(), lane_in.getSpeed(), command=COMMANDS[cmd]))
            pieces.append(RoutePiece(mixed[u1:hi], lane_out.getWidth(), lane_out.getSpeed()))
        if conn is None:
            break
        chain = _via_chain(net, conn)
        shape = np.concatenate([np.array(l.getShape()) for l in chain]) if chain else np.stack([b[-1], np.array(
            conn.getToLane().getShape()[0])])
        signal = None
        if conn.getTLSID():
            signal = Signal("traffic_light", conn.getTLSID(), conn.getTLLinkIndex())
        elif conn.getState() in ("s", "w"):
            signal = Signal("stop_sign", edge.getToNode().getID())
        speed = chain[0].getSpeed() if chain else lane_out.getSpeed()
        pieces.append(RoutePiece(shape, lane_out.getWidth(), speed, in_junction=True,
                                 command=COMMANDS[_DIRECTION_COMMAND[conn.getDirection()]], signal=signal))
        lane_in = conn.getToLane()
    return [p for p in pieces if len(p.points) >= 1]


# --- the backend ---------------------------------------------------------------------------------------------------

class SumoBackend(Backend):
    name = "sumo"

    def __init__(self) -> None:
        import libsumo

        self.ls = libsumo
        self._started = False
        self._ticks = 0  # of the runner (20 Hz) since the route started
        self._ticks_per_sumo_step = int(round(SUMO_STEP / self.dt))
        self._movers: list[Actor] | None = None
        self._roadmap: RoadMap | None = None
        self._types: dict[str, str] = {}
        self._scripted: list[Actor] = []  # scenario vehicles to mirror at the next SUMO step
        self._mirrored: set[str] = set()

    def prepare(self, town: TownSpec) -> None:
        build_town(town)

    def _net(self, town: TownSpec) -> str:
        return str(build_town(town) / "town.net.xml")

    def roadmap(self, town: TownSpec) -> RoadMap:
        return _roadmap(town.id, self._net(town))

    def sample_route(self, town: TownSpec, index: int, seed: int, length_m: float) -> Route:
        return sample_sumo_route(town, self._net(town), index, seed, length_m)

    def start_route(self, town: TownSpec, route: Route, seed: int, density: str) -> EgoState:
        from traci import constants as tc

        folder = build_town(town)
        warm = WARM_TIMES[seed % len(WARM_TIMES)]
        args = ["-n", str(folder / "town.net.xml"), "-r", str(folder / f"traffic-{density}.rou.xml"), *SIM_ARGS,
                *_traffic_args(folder, density), "--load-state", str(folder / f"state-{density}-{warm}.xml.gz")]
        if self._started:
            self.ls.load(args)
        else:
            self.ls.start(["sumo", *args])
            self._started = True
        self._roadmap = self.roadmap(town)
        d = route.dense[1] - route.dense[0]
        ego = EgoState(float(route.dense[0, 0]), float(route.dense[0, 1]), math.atan2(d[1], d[0]), 0.0)
        self.ls.route.add("ego_route", route.edges)
        self._add_ego()
        self._place(ego)
        self.ls.simulation.step()
        # A clear start: background vehicles near the ego's start are taken out (as CARLA spawns on free spots).
        for vid in self.ls.vehicle.getIDList():
            x, y = self.ls.vehicle.getPosition(vid)
            if vid != EGO_ID and math.hypot(x - ego.x, y - ego.y) < START_CLEARANCE:
                self.ls.vehicle.remove(vid)
        self._tc = tc
        self._subscribe()
        self.ls.simulation.step()
        self._ticks = 0
        self._movers = None
        self._scripted, self._mirrored = [], set()
        return ego

    def _add_ego(self) -> None:
        self.ls.vehicle.add(EGO_ID, "ego_route", typeID="ego", depart="now")
        self.ls.vehicle.setSpeedMode(EGO_ID, 32)  # SUMO must not override the speeds our model produces
        self.ls.vehicle.setLaneChangeMode(EGO_ID, 0)

    def _subscribe(self) -> None:
        tc = self._tc
        variables = [tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_TYPE]
        self.ls.vehicle.subscribeContext(EGO_ID, tc.CMD_GET_VEHICLE_VARIABLE, 60.0, variables)
        self.ls.vehicle.subscribeContext(EGO_ID, tc.CMD_GET_PERSON_VARIABLE, 60.0, variables)

    def mirror(self, scripted: list[Actor]) -> None:
        self._scripted = [a for a in scripted if a.cls in ("car", "truck", "bus")]

    def _place_mirrored(self) -> None:
        """Scenario vehicles as SUMO vehicles, positioned as the ego is (SUMO takes no say in their motion)."""
        wanted = {a.id for a in self._scripted}
        existing = set(self.ls.vehicle.getIDList())
        for vid in (self._mirrored - wanted) & existing:
            self.ls.vehicle.remove(vid)
        for a in self._scripted:
            if a.id not in existing:
                self.ls.vehicle.add(a.id, "ego_route", typeID=a.cls, depart="now")
                self.ls.vehicle.setSpeedMode(a.id, 32)
                self.ls.vehicle.setLaneChangeMode(a.id, 0)
            fx, fy = a.x + math.cos(a.yaw) * a.length / 2, a.y + math.sin(a.yaw) * a.length / 2
            try:
                self.ls.vehicle.moveToXY(a.id, "", -1, fx, fy, angle=(90.0 - math.degrees(a.yaw)) % 360.0,
                                         keepRoute=2)
                self.ls.vehicle.setSpeed(a.id, a.speed)
            except self.ls.TraCIException:
                wanted.discard(a.id)  # SUMO let it arrive at the end of its route: added again next step
        self._mirrored = wanted

    def _place(self, ego: EgoState) -> None:
        # SUMO positions a vehicle by its front bumper and its angle is clockwise from north in degrees.
        fx = ego.x + math.cos(ego.yaw) * EGO_LENGTH / 2
        fy = ego.y + math.sin(ego.yaw) * EGO_LENGTH / 2
        angle = (90.0 - math.degrees(ego.yaw)) % 360.0
        try:
            self.ls.vehicle.moveToXY(EGO_ID, "", -1, fx, fy, angle=angle, keepRoute=2)
        except self.ls.TraCIException:
            # SUMO let the ego arrive (an agent drove it onto a dead end or past its route's end): put it back, so
            # the infraction monitor, not the simulator, decides how the route ends.
            self._add_ego()
            self.ls.vehicle.moveToXY(EGO_ID, "", -1, fx, fy, angle=angle, keepRoute=2)
            if getattr(self, "_tc", None) is not None:
                self._subscribe()
        self.ls.vehicle.setSpeed(EGO_ID, ego.speed)

    def step(self, ego: EgoState) -> None:
        # SUMO advances every SUMO_STEP; between its steps the others are extrapolated (see actors).
        self._ticks += 1
        if self._ticks % self._ticks_per_sumo_step == 0:
            self._place(ego)
            if self._scripted or self._mirrored:
                self._place_mirrored()
            self.ls.simulation.step()
            self._movers = None

    def _sumo_movers(self) -> list[Actor]:
        """Everyone SUMO reported around the ego at its last step, converted once per step."""
        if self._movers is None:
            tc = self._tc
            movers = []
            results = self.ls.vehicle.getContextSubscriptionResults(EGO_ID) or {}
            for aid, r in results.items():
                cls = r[tc.VAR_TYPE]
                if aid == EGO_ID or cls not in _SIZES or is_scripted(aid):
                    continue
                length, width, height = _SIZES[cls]
                yaw = math.radians(90.0 - r[tc.VAR_ANGLE])
                fx, fy = r[tc.VAR_POSITION]
                movers.append(Actor(aid, cls, fx - math.cos(yaw) * length / 2, fy - math.sin(yaw) * length / 2,
                                    wrap_angle(yaw), length, width, height, max(0.0, r[tc.VAR_SPEED])))
            self._movers = movers
        return self._movers

    def actors(self, ego: EgoState, radius: float = 50.0) -> list[Actor]:
        ahead = (self._ticks % self._ticks_per_sumo_step) * self.dt  # [s] since SUMO's last step
        out = []
        for a in self._sumo_movers():
            if ahead:
                a = Actor(a.id, a.cls, a.x + a.vx * ahead, a.y + a.vy * ahead, a.yaw, a.length, a.width, a.height,
                          a.speed)
            if math.hypot(a.x - ego.x, a.y - ego.y) <= radius:
                out.append(a)
        for prop in self._roadmap.props:
            if math.hypot(prop.x - ego.x, prop.y - ego.y) <= radius:
                out.append(prop)
        out.sort(key=lambda a: a.id)
        return out

    def signal_states(self, route: Route, s: float) -> dict[int, str]:
        states: dict[int, str] = {}
        programs: dict[str, str] = {}
        for k, sig in enumerate(route.signals):
            if not (s - 20.0 <= sig.s_stop <= s + 100.0):
                continue
            if sig.kind == "traffic_light":
                if sig.id not in programs:
                    programs[sig.id] = self.ls.trafficlight.getRedYellowGreenState(sig.id)
                states[k] = programs[sig.id][sig.link_index]
            else:
                states[k] = "s"
        return states

    def light_states(self, roadmap: RoadMap, ego: EgoState, radius: float = 60.0) -> dict[str, str]:
        props = {p.id: p for p in roadmap.props}
        programs: dict[str, str] = {}
        out = {}
        for pid, (tls, link) in roadmap.prop_signals.items():
            p = props[pid]
            if math.hypot(p.x - ego.x, p.y - ego.y) <= radius:
                if tls not in programs:
                    programs[tls] = self.ls.trafficlight.getRedYellowGreenState(tls)
                out[pid] = programs[tls][link]
        return out

    @property
    def time(self) -> float:
        return round(self._ticks * self.dt, 6)

    def close(self) -> None:
        if self._started:
            self.ls.close()
            self._started = False
