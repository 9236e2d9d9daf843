"""Routes: start, goal, the edge sequence, the dense route (1 m points), junction commands, far target points.

A backend turns a seed into an ordered list of `RoutePiece`s (lane polylines and junction connectors);
`Route.from_pieces` turns those into the dense route and everything derived from it, the same for every backend.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from promptdrive.common.definitions import COMMANDS

from .geometry import resample_polyline

# High-level commands: CARLA's RoadOption ids, as InterFuser and TransFuser use them.
DENSE_SPACING = 1.0  # [m] between dense route points
COMMAND_LEAD = 20.0  # [m] a junction's command is announced this far before its entry
FAR_TARGET_SPACING = 50.0  # [m] at most between two far target points (CARLA's sparse GPS plan)
STOP_ZONE = 5.0  # [m] before a stop line where a stop sign demands a full stop


@dataclass
class RoutePiece:
    """A stretch of the route: one lane (or one junction connector) with its attributes."""

    points: np.ndarray  # (K, 2) [m] world
    width: float  # [m]
    speed_limit: float  # [m/s]
    in_junction: bool = False
    command: int = COMMANDS["follow_lane"]
    signal: "Signal | None" = None  # signal controlling the entry of this junction piece (s fields filled later)


@dataclass
class Signal:
    """A traffic light or stop sign on the route, located by arc length along the dense route."""

    kind: str  # "traffic_light" | "stop_sign"
    id: str  # traffic light id in the simulator, or the junction id for a stop sign
    link_index: int = -1  # index into the light's state string
    s_stop: float = 0.0  # [m] the stop line (junction entry)
    s_exit: float = 0.0  # [m] junction exit
    x: float = 0.0  # [m] stop line position (world)
    y: float = 0.0


@dataclass
class Route:
    index: int
    town: str
    seed: int
    edges: list[str]
    dense: np.ndarray  # (N, 2) [m]
    command: np.ndarray  # (N,) int RoadOption per dense point
    speed_limit: np.ndarray  # (N,) [m/s]
    width: np.ndarray  # (N,) [m] lane width
    in_junction: np.ndarray  # (N,) bool
    signals: list[Signal] = field(default_factory=list)
    far_targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (M, 2) [m]
    far_commands: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # (M,)
    far_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # (M,) dense index of each

    @property
    def length(self) -> float:
        """[m] along the dense route."""
        return float(len(self.dense) - 1) * DENSE_SPACING

    @property
    def start(self) -> np.ndarray:
        return self.dense[0]

    @property
    def goal(self) -> np.ndarray:
        return self.dense[-1]

    @classmethod
    def from_pieces(cls, index: int, town: str, seed: int, edges: list[str], pieces: list[RoutePiece]) -> "Route":
        polyline, owner = [], []
        for k, piece in enumerate(pieces):
            pts = np.asarray(piece.points, dtype=np.float64)
            if polyline and np.linalg.norm(pts[0] - polyline[-1][-1]) < 1e-6:
                pts = pts[1:]
            polyline.append(pts)
            owner.append(np.full(len(pts), k))
        raw = np.concatenate(polyline)
        raw_owner = np.concatenate(owner)
        raw_arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(raw, axis=0), axis=1))])
        dense = resample_polyline(raw, DENSE_SPACING)
        arc = np.arange(len(dense)) * DENSE_SPACING
        # A segment belongs to the piece of its end vertex (a piece's first vertex may be the previous one's last).
        piece_of = raw_owner[np.clip(np.searchsorted(raw_arc, arc, side="left"), 0, len(raw_owner) - 1)]
        command = np.array([pieces[k].command for k in piece_of], dtype=np.int64)
        speed_limit = np.array([pieces[k].speed_limit for k in piece_of])
        width = np.array([pieces[k].width for k in piece_of])
        in_junction = np.array([pieces[k].in_junction for k in piece_of], dtype=bool)

        signals: list[Signal] = []
        junction_spans: list[tuple[int, int]] = []
        for k, piece in enumerate(pieces):
            if not piece.in_junction:
                continue
            idx = np.flatnonzero(piece_of == k)
            if len(idx) == 0:
                continue
            first, last = int(idx[0]), int(idx[-1])
            junction_spans.append((first, last))
            # Announce the junction's turn command before the junction entry.
            lead = max(0, first - int(COMMAND_LEAD / DENSE_SPACING))
            approach = command[lead:first]
            command[lead:first] = np.where(approach == COMMANDS["follow_lane"], piece.command, approach)
            if piece.signal is not None:
                sig = piece.signal
                sig.s_stop, sig.s_exit = first * DENSE_SPACING, (last + 1) * DENSE_SPACING
                sig.x, sig.y = float(dense[first, 0]), float(dense[first, 1])
                signals.append(sig)

        # Far targets: every junction entry and exit, the goal, and at most FAR_TARGET_SPACING apart between them.
        anchors = sorted({0, len(dense) - 1, *[a for a, _ in junction_spans], *[b for _, b in junction_spans]})
        far_idx: list[int] = []
        for a, b in zip(anchors[:-1], anchors[1:]):
            n = int(np.ceil((b - a) * DENSE_SPACING / FAR_TARGET_SPACING))
            far_idx.extend(int(round(a + (b - a) * j / n)) for j in range(1, n + 1))
        far_idx = sorted(set(far_idx)) or [len(dense) - 1]
        return cls(
            index=index, town=town, seed=seed, edges=list(edges), dense=dense, command=command,
            speed_limit=speed_limit, width=width, in_junction=in_junction, signals=signals,
            far_targets=dense[far_idx], far_commands=command[np.maximum(np.array(far_idx) - 1, 0)],
            far_index=np.array(far_idx, dtype=np.int64),
        )

    def to_dict(self) -> dict:
        return {
            "index": self.index, "town": self.town, "seed": self.seed, "edges": self.edges,
            "length_m": round(self.length, 2),
            "start": [round(float(v), 3) for v in self.start], "goal": [round(float(v), 3) for v in self.goal],
            "dense": np.round(self.dense, 3).tolist(), "command": self.command.tolist(),
            "speed_limit": np.round(self.speed_limit, 3).tolist(), "width": np.round(self.width, 3).tolist(),
            "in_junction": self.in_junction.astype(int).tolist(),
            "signals": [vars(s) for s in self.signals],
            "far_targets": np.round(self.far_targets, 3).tolist(), "far_commands": self.far_commands.tolist(),
            "far_index": self.far_index.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Route":
        return cls(
            index=d["index"], town=d["town"], seed=d["seed"], edges=list(d["edges"]),
            dense=np.array(d["dense"], dtype=np.float64).reshape(-1, 2), command=np.array(d["command"], dtype=np.int64),
            speed_limit=np.array(d["speed_limit"]), width=np.array(d["width"]),
            in_junction=np.array(d["in_junction"], dtype=bool), signals=[Signal(**s) for s in d["signals"]],
            far_targets=np.array(d["far_targets"], dtype=np.float64).reshape(-1, 2),
            far_commands=np.array(d["far_commands"], dtype=np.int64),
            far_index=np.array(d["far_index"], dtype=np.int64),
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))


class RouteTracker:
    """Follows a vehicle's progress along a route: the nearest dense point within a window ahead of the last one.

    The window keeps progress monotone and stops a loop in the route from jumping ahead.
    """

    WINDOW_BACK = 3  # [points]
    WINDOW_AHEAD = 20  # [points]

    def __init__(self, route: Route):
        self.route = route
        self.index = 0
        self.distance = 0.0  # [m] from the route at the last update

    def update(self, x: float, y: float) -> int:
        lo = max(0, self.index - self.WINDOW_BACK)
        window = self.route.dense[lo : self.index + self.WINDOW_AHEAD]
        d2 = ((window - (x, y)) ** 2).sum(axis=1)
        k = int(np.argmin(d2))
        self.distance = float(np.sqrt(d2[k]))
        self.index = max(self.index, lo + k)
        return self.index

    @property
    def s(self) -> float:
        """[m] arc length of the progress point."""
        return self.index * DENSE_SPACING

    def offset(self, x: float, y: float) -> float:
        """[m] how far (x, y) lies along the route past the progress point (its projection on the segment to the
        next dense point), in [-DENSE_SPACING, DENSE_SPACING]: what the index alone rounds away."""
        dense, i = self.route.dense, self.index
        j = min(i + 1, len(dense) - 1)
        if j == i:
            return 0.0
        seg = dense[j] - dense[i]
        along = float(((x, y) - dense[i]) @ seg) / max(float(seg @ seg), 1e-12) * DENSE_SPACING
        return max(-DENSE_SPACING, min(DENSE_SPACING, along))
