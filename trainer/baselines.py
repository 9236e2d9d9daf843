"""Trivial baselines a driving model must beat, and the route-following prior it predicts residuals over.

- `cv_straight`: the current speed held, straight ahead;
- `cv_route`: the current speed held along the route's next points (`route_ahead`);
- `stop`: standing still.

Their waypoint L1 is measured as the model's (driver_loss: mean absolute coordinate error, rows with valid
waypoints), on the same validation rows.
"""

from __future__ import annotations

import numpy as np
from promptdrive.common.definitions import N_WAYPOINTS, WAYPOINT_DT

BASELINES = ("cv_straight", "cv_route", "stop")


def along_route(route_ahead, distances: np.ndarray) -> np.ndarray:
    """(len(distances), 2) points at the given arc lengths [m] along the polyline that starts at the ego (the
    origin) and goes through `route_ahead`; past its end, straight on along its last segment."""
    pts = np.vstack([np.zeros((1, 2)), np.asarray(route_ahead, dtype=np.float64).reshape(-1, 2)])
    seg = np.diff(pts, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    keep = lengths > 1e-6
    pts, seg, lengths = np.vstack([pts[:1], pts[1:][keep]]), seg[keep], lengths[keep]
    if len(lengths) == 0:
        return np.stack([distances, np.zeros_like(distances)], axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    out = np.empty((len(distances), 2))
    for k, d in enumerate(distances):
        j = min(int(np.searchsorted(cum, d, side="right")) - 1, len(lengths) - 1)
        t = (d - cum[j]) / lengths[j]
        out[k] = pts[j] + seg[j] * t
    return out


def prediction(name: str, speed: float, route_ahead) -> np.ndarray:
    """(4, 2) waypoints [m] of a trivial baseline."""
    distances = speed * WAYPOINT_DT * np.arange(1, N_WAYPOINTS + 1)
    if name == "stop":
        return np.zeros((N_WAYPOINTS, 2))
    if name == "cv_straight":
        return np.stack([distances, np.zeros(N_WAYPOINTS)], axis=1)
    if name == "cv_route":
        return along_route(route_ahead, distances)
    raise ValueError(f"unknown baseline {name!r}: expected one of {', '.join(BASELINES)}")
