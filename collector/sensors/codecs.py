"""The sensor codecs, in one place: what a stored frame's bytes mean, given the calibration its log records.

Camera: a JPEG of the size the calibration gives (:class:`CameraLayout`). LiDAR: a (beams, azimuths) uint16 range
image in centimetres (row 0 the lowest beam, column j at azimuth ``-pi + (j + 0.5) * 2 pi / azimuths``, 0 = no
return), the ego-frame points along its beams (:class:`LidarSpec`, rebuilt from the calibration with
:meth:`LidarSpec.from_calibration`) and TransFuser's BEV of them (:class:`BevGrid`). The collector encodes with
these; the descriptor, the trainer and the evaluator decode with them. A leaf: it imports nothing of PromptDrive but
the error base (docs/design.md section 2).
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from promptdrive.common.errors import PromptDriveError

CM_PER_M = 100.0
RANGE_UNIT_M = 0.01  # [m] one unit of the stored range image (what the calibration's range_unit_m says)
UINT16_MAX = 65535  # largest storable range [cm] (655.35 m)


class CalibrationError(PromptDriveError, ValueError):
    """A recorded calibration these codecs cannot decode with: names the key and what was expected."""


@dataclass(frozen=True)
class LidarSpec:
    """A spinning LiDAR mounted on the ego (defaults: 32 beams, 0.5 deg azimuth steps, -25..+5 deg, 50 m, on the
    roof 1.3 m ahead of the centre and 2.5 m up, like TransFuser's)."""

    beams: int = 32
    azimuths: int = 720
    fov_down_deg: float = -25.0  # [deg] elevation of the lowest beam (negative looks down)
    fov_up_deg: float = 5.0  # [deg] elevation of the highest beam
    max_range: float = 50.0  # [m] along the beam; farther hits are no return
    x: float = 1.3  # [m] mount in the ego frame (forward of the centre)
    y: float = 0.0  # [m] (left)
    z: float = 2.5  # [m] (above the ground)

    def __post_init__(self) -> None:
        if self.beams < 1 or self.azimuths < 1:
            raise ValueError(f"LidarSpec: needs at least one beam and one azimuth, got {self.beams}x{self.azimuths}")
        if not -90.0 < self.fov_down_deg <= self.fov_up_deg < 90.0:
            raise ValueError(f"LidarSpec: fov {self.fov_down_deg}..{self.fov_up_deg} deg must rise within (-90, 90)")
        if self.z <= 0.0 or self.max_range <= 0.0:
            raise ValueError("LidarSpec: the mount must sit above the ground and max_range be positive")

    @property
    def elevations(self) -> np.ndarray:
        """(beams,) elevation of each beam [rad], evenly spaced from fov_down to fov_up inclusive; beam 0 is the
        lowest."""
        return np.radians(np.linspace(self.fov_down_deg, self.fov_up_deg, self.beams))

    @property
    def azimuth_angles(self) -> np.ndarray:
        """(azimuths,) azimuth of each column [rad], counter-clockwise from the ego's +x:
        ``az_j = -pi + (j + 0.5) * 2 pi / azimuths``. Column 0 looks backwards, just right of straight back; the
        middle columns look forward (az = -+ half a step); the last column looks backwards, just left of straight
        back; a column at +pi/2 looks left."""
        return -math.pi + (np.arange(self.azimuths) + 0.5) * (2.0 * math.pi / self.azimuths)

    def calibration(self) -> dict:
        """The LiDAR's calibration as a log records it (and a corpus's info.json): the spec's fields, the angle of
        every beam and column [deg] and the range image's unit."""
        return {**asdict(self), "elevations_deg": np.degrees(self.elevations).round(6).tolist(),
                "azimuths_deg": np.degrees(self.azimuth_angles).round(6).tolist(), "range_unit_m": RANGE_UNIT_M}

    @classmethod
    def from_calibration(cls, calibration: dict) -> LidarSpec:
        """The spec a recorded LiDAR calibration describes. Refused (CalibrationError) where a key is missing or the
        recorded angles or range unit are not the ones the spec gives: a geometry these codecs cannot decode."""
        missing = [f.name for f in fields(cls) if f.name not in calibration]
        if missing:
            raise CalibrationError(f"LiDAR calibration: no {', '.join(missing)}")
        try:
            spec = cls(**{f.name: calibration[f.name] for f in fields(cls)})
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"LiDAR calibration: {e}") from None
        # Extra keys are fine (a newer writer may append some); the ones the spec gives must agree.
        differ = [k for k, v in spec.calibration().items() if k not in asdict(spec) and calibration.get(k) != v]
        if differ:
            raise CalibrationError(f"LiDAR calibration: {', '.join(differ)} not the ones {spec} gives (evenly spaced "
                                   "beams and columns, centimetres)")
        return spec


@functools.lru_cache(maxsize=16)
def ray_directions(spec: LidarSpec) -> np.ndarray:
    """(3, beams * azimuths) float32 unit directions of the rays, row-major over (beam, column); read-only."""
    el, az = spec.elevations, spec.azimuth_angles
    cos_el = np.cos(el)
    # float32 is ~3 um at 50 m.
    dirs = np.stack(
        [
            (cos_el[:, None] * np.cos(az)[None, :]).reshape(-1),
            (cos_el[:, None] * np.sin(az)[None, :]).reshape(-1),
            np.repeat(np.sin(el), spec.azimuths),
        ]
    ).astype(np.float32)
    dirs.setflags(write=False)
    return dirs


def encode_ranges(ranges: np.ndarray) -> np.ndarray:
    """Ranges [m] to uint16 centimetres (round to the nearest cm; 0 stays 0; clipped to [0, 65535])."""
    cm = np.round(np.asarray(ranges, dtype=np.float64) * CM_PER_M)
    return np.clip(cm, 0, UINT16_MAX).astype(np.uint16)


def decode_ranges(range_cm: np.ndarray) -> np.ndarray:
    """uint16 centimetres to float32 metres (0 stays 0 = no return)."""
    return (np.asarray(range_cm, dtype=np.float64) / CM_PER_M).astype(np.float32)


def points_from_ranges(spec: LidarSpec, ranges: np.ndarray) -> np.ndarray:
    """(M, 3) float32 ego-frame points [m] of the non-zero returns of a (beams, azimuths) range image [m], in
    row-major order over (beam, column)."""
    r = np.asarray(ranges, dtype=np.float32)
    if r.shape != (spec.beams, spec.azimuths):
        raise ValueError(f"points_from_ranges: ranges of shape {r.shape}, spec wants {(spec.beams, spec.azimuths)}")
    r = r.reshape(-1)
    idx = np.flatnonzero(r)  # row-major over (beam, column)
    rr = r[idx]
    dirs = ray_directions(spec)
    pts = np.empty((len(idx), 3), dtype=np.float32)
    for axis, origin in enumerate((spec.x, spec.y, spec.z)):
        np.multiply(dirs[axis, idx], rr, out=pts[:, axis])
        pts[:, axis] += origin
    return pts


def _bev_shape(pixels_per_m: float, ahead_m: float, side_m: float, clip: int) -> tuple[int, int]:
    """(rows, columns) of the BEV grid; checks that `clip` fits its uint8 counts."""
    if not 0 <= clip <= 255:
        raise ValueError(f"bev: clip {clip} does not fit uint8")
    return round(ahead_m * pixels_per_m), round(2.0 * side_m * pixels_per_m)


def bev(
    points: np.ndarray,
    pixels_per_m: float = 8.0,
    ahead_m: float = 32.0,
    side_m: float = 16.0,
    split_height: float = 0.2,
    clip: int = 5,
) -> np.ndarray:
    """Bird's-eye-view histogram of ego-frame points [m], as TransFuser 2022: (2, H, W) uint8 with
    H = ahead_m * pixels_per_m and W = 2 side_m * pixels_per_m (256 x 256 by default).

    The grid covers x in [0, ahead_m) forward of the ego centre and y in [-side_m, side_m). Row 0 is the FAR end
    (x just under ahead_m), the last row is at the ego (x in [0, 1 / pixels_per_m)); column 0 is the LEFT edge
    (y just under +side_m), the last column the right edge (y = -side_m). Points outside are dropped (x = ahead_m,
    y = side_m and x < 0 included). Channel 0 counts points with z <= split_height [m] (ground level), channel 1
    points with z > split_height (obstacles); each count is clipped at `clip`.
    """
    n_rows, n_cols = _bev_shape(pixels_per_m, ahead_m, side_m, clip)
    p = np.asarray(points).reshape(-1, 3)
    if not np.issubdtype(p.dtype, np.floating):
        p = p.astype(np.float64)
    # Bin from the grid's lower edges with np.floor before the cast (a bare cast folds x in (-1/ppm, 0) into the
    # ego row), drop what falls outside, then flip so the far end and the left edge come first.
    bx = np.floor(p[:, 0] * pixels_per_m)
    by = np.floor((p[:, 1] + side_m) * pixels_per_m)
    k = np.flatnonzero((bx >= 0) & (bx < n_rows) & (by >= 0) & (by < n_cols))
    cell = (n_rows * n_cols - 1) - (bx[k] * n_cols + by[k]).astype(np.int64)
    flat = (p[k, 2] > split_height) * (n_rows * n_cols) + cell
    counts = np.bincount(flat, minlength=2 * n_rows * n_cols)
    np.minimum(counts, clip, out=counts)  # in place: a fresh 1 MB array costs more than the histogram
    return counts.astype(np.uint8).reshape(2, n_rows, n_cols)


@functools.lru_cache(maxsize=16)
def _bev_reach(spec: LidarSpec, pixels_per_m: float, n_rows: int, n_cols: int, side_m: float) -> np.ndarray:
    """(beams * azimuths,) uint16: per ray, a range [cm] beyond which its point cannot fall in the BEV grid.

    Generous by a cell and 2 cm (float32 rounding is ~1e-5 m at 50 m): it only picks the rays worth binning,
    the binning itself decides."""
    dirs = ray_directions(spec).astype(np.float64)
    cell = 1.0 / pixels_per_m
    reach = np.full(dirs.shape[1], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for d, origin, lo, hi in ((dirs[0], spec.x, -cell, (n_rows + 1) * cell),
                                  (dirs[1], spec.y, -side_m - cell, (n_cols + 1) * cell - side_m)):
            reach = np.where(d > 0.0, np.minimum(reach, (hi - origin) / d), reach)
            reach = np.where(d < 0.0, np.minimum(reach, (lo - origin) / d), reach)
    out = np.clip(np.ceil(np.maximum(reach, 0.0) * CM_PER_M) + 2.0, 0, UINT16_MAX).astype(np.uint16)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=4)
def _ones_u16(n: int) -> np.ndarray:
    out = np.ones(n, np.uint16)
    out.setflags(write=False)
    return out


def bev_from_range_cm(
    spec: LidarSpec,
    range_cm: np.ndarray,
    pixels_per_m: float = 8.0,
    ahead_m: float = 32.0,
    side_m: float = 16.0,
    split_height: float = 0.2,
    clip: int = 5,
) -> np.ndarray:
    """The BEV of a stored range image, bit for bit ``bev(points_from_ranges(spec, decode_ranges(range_cm)), ...)``
    (same arguments) in a third of the time: only the rays that can reach the grid are turned into points (with
    the same float32 arithmetic), and the histogram is clipped where it has counts."""
    n_rows, n_cols = _bev_shape(pixels_per_m, ahead_m, side_m, clip)
    cm = np.asarray(range_cm)
    if cm.shape != (spec.beams, spec.azimuths) or cm.dtype != np.uint16 or 2 * n_rows * n_cols >= 2**24:
        # Not a stored range image, or a grid whose cell numbers float32 cannot hold: the reference path.
        return bev(points_from_ranges(spec, decode_ranges(cm)), pixels_per_m, ahead_m, side_m, split_height, clip)
    c = cm.reshape(-1)
    idx = np.flatnonzero((c != 0) & (c <= _bev_reach(spec, pixels_per_m, n_rows, n_cols, side_m)))
    r = (c[idx].astype(np.float64) / CM_PER_M).astype(np.float32)  # decode_ranges
    dirs = ray_directions(spec)
    xyz = []
    for axis, origin in enumerate((spec.x, spec.y, spec.z)):  # points_from_ranges
        v = dirs[axis][idx] * r
        v += origin
        xyz.append(v)
    x, y, z = xyz
    # bev(): the same floors, then integer cell numbers (exact: the grid is under 2**24 cells).
    bx = np.floor(x * pixels_per_m).astype(np.intp)
    by = np.floor((y + side_m) * pixels_per_m).astype(np.intp)
    n = n_rows * n_cols
    inside = (bx >= 0) & (bx < n_rows) & (by >= 0) & (by < n_cols)
    flat = np.where(inside, (n - 1) - (bx * n_cols + by) + (z > split_height) * n, 2 * n)  # 2 n: outside
    if len(c) < 2**16:  # the histogram in uint16 (a quarter of bincount's int64): it stays in cache
        counts = np.zeros(2 * n + 1, np.uint16)
        np.add.at(counts, flat, _ones_u16(len(c))[: len(flat)])
    else:
        counts = np.bincount(flat, minlength=2 * n + 1)
    grid = np.zeros(2 * n + 1, np.uint8)  # + the outside points' cell
    grid[flat] = np.minimum(counts[flat], clip)  # only the cells with points
    return grid[: 2 * n].reshape(2, n_rows, n_cols)


@dataclass(frozen=True)
class BevGrid:
    """TransFuser's BEV grid (the defaults): 8 px/m over 32 m ahead and +-16 m to the side (256 x 256), two height
    bins split 0.2 m above the ground, counts clipped at 5. Its fields are the keyword arguments of :func:`bev`."""

    pixels_per_m: float = 8.0
    ahead_m: float = 32.0
    side_m: float = 16.0
    split_height: float = 0.2
    clip: int = 5

    def __post_init__(self) -> None:
        _bev_shape(self.pixels_per_m, self.ahead_m, self.side_m, self.clip)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of each channel."""
        return _bev_shape(self.pixels_per_m, self.ahead_m, self.side_m, self.clip)

    @classmethod
    def from_dict(cls, d: dict) -> BevGrid:
        try:
            return cls(**{f.name: d[f.name] for f in fields(cls)})
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"BEV grid {d}: expected the keys {[f.name for f in fields(cls)]} ({e})") from None


def range_image(data: bytes, spec: LidarSpec) -> np.ndarray:
    """A stored range image (little-endian uint16 centimetres, as a corpus's `lidar_range_cm`) as its
    (beams, azimuths) array; CalibrationError where its size is not the spec's."""
    if len(data) != 2 * spec.beams * spec.azimuths:
        raise CalibrationError(f"range image of {len(data)} bytes, the LiDAR's {spec.beams}x{spec.azimuths} "
                               f"uint16 would be {2 * spec.beams * spec.azimuths}")
    return np.frombuffer(data, "<u2").reshape(spec.beams, spec.azimuths)


@dataclass(frozen=True)
class CameraLayout:
    """The front camera's image as a decoder needs it: its size and the centre view's focal length [px]."""

    height: int
    width: int
    focal_px: float  # of the view looking straight ahead

    @classmethod
    def from_calibration(cls, calibration: dict) -> CameraLayout:
        """From a recorded camera calibration (the image's size, format and its cameras, each with yaw_deg and
        fx); CalibrationError where one is missing or the image is not a JPEG."""
        try:
            if calibration["format"] != "jpeg":
                raise CalibrationError(f"camera calibration: format {calibration['format']!r}, expected 'jpeg'")
            centre = min(calibration["cameras"], key=lambda c: abs(c["yaw_deg"]))
            return cls(int(calibration["image_height"]), int(calibration["image_width"]), float(centre["fx"]))
        except (KeyError, TypeError, ValueError) as e:
            raise CalibrationError(f"camera calibration: {type(e).__name__} {e} (expected image_height, image_width, "
                                   "format and cameras with yaw_deg and fx)") from None


def decode_jpeg(data: bytes, layout: CameraLayout) -> np.ndarray | None:
    """The (height, width, 3) BGR image of a stored JPEG; None where it does not decode to the layout's size."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return img if img is not None and img.shape[:2] == (layout.height, layout.width) else None


def bev_picture(range_cm: np.ndarray, spec: LidarSpec, size: int = 320) -> np.ndarray:
    """The model's 2-channel bird's-eye view as a picture for people (BGR uint8, size × size): ground returns grey,
    returns above the ground orange, the ego's box (4.6 × 2 m) green at the bottom centre."""
    grid = bev(points_from_ranges(spec, decode_ranges(range_cm))).astype(np.float32) / 5.0
    img = grid[0][..., None] * np.array([170, 170, 170], np.float32)
    img = np.maximum(img, grid[1][..., None] * np.array([40, 160, 255], np.float32))
    img = cv2.resize(img.astype(np.uint8), (size, size), interpolation=cv2.INTER_NEAREST)
    k = size / 256  # pixels per BEV cell (8 px/m)
    cx = size // 2
    cv2.rectangle(img, (round(cx - 8 * k), round(size - 1 - 18.4 * k)), (round(cx + 8 * k), size - 1),
                  (80, 220, 80), 1)
    return img
