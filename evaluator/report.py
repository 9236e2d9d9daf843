"""`pd-eval report DIR... --out REPORT`: a static web site over evaluations of one benchmark, from their
results.json and route logs alone (nothing is simulated again), deterministic (same inputs, same bytes).

    REPORT/index.html                  Table I shape, DS per town, abilities, infractions per km, every route
    REPORT/compare.html                route by route: which routes one evaluation passes and another fails
    REPORT/routes/<eval>/<route>.html  the map with the driven path and the infractions, speed / controls / RC and
                                       IP / latency over time, the LM's answers, camera and LiDAR at each infraction
    REPORT/img/..., REPORT/style.css, REPORT/foxglove-layout.json, REPORT/report.json (what it was made from)

No script, no network: it opens from a file or a USB stick. Plots are inline SVG.
"""

from __future__ import annotations

import html
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from tqdm import tqdm

from promptdrive.collector.reader import LogError, RouteLog
from promptdrive.collector.infractions import PENALTY
from promptdrive.common.definitions import LEADERBOARD_NAMES
from promptdrive.common.errors import BadValue
from promptdrive.common.outputs import OutputKind, read_json_object, write_atomic

from .abilities import ABILITY_LABELS
from .table import COLUMNS, ability_rows, load_results, method_of, rows_of

REPORT_FILE = "report.json"
WRITTEN_BY = "pd-eval report"
BEFORE_S = 3.0  # [s] the second look before an infraction
MAX_SHOWN_INFRACTIONS = 12  # per route, with pictures (a car that barely drives has hundreds)
MAX_ANSWERS = 60  # LM answers listed per route (where the text changes)
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")
KIND_COLOURS = {"collision_pedestrian": "#d62728", "collision_vehicle": "#ff7f0e", "collision_static": "#8c564b",
                "red_light": "#e41a1c", "stop_sign": "#984ea3", "outside_route_lanes": "#999999",
                "route_deviation": "#000000", "blocked": "#555555", "timeout": "#555555"}


def _owns(folder: Path) -> bool:
    return (read_json_object(folder / REPORT_FILE) or {}).get("written_by") == WRITTEN_BY


REPORT = OutputKind("report", f"one holds the {REPORT_FILE} of pd-eval report", _owns)


@dataclass
class Evaluation:
    folder: Path
    slug: str  # its folder's name in the report
    data: dict
    colour: str

    @property
    def method(self) -> str:
        return method_of(self.data["promptdrive"])

    @property
    def records(self) -> list[dict]:
        return self.data["_checkpoint"]["records"]


def _e(text) -> str:
    return html.escape(str(text), quote=True)


def _page(title: str, body: str, depth: int = 0) -> str:
    up = "../" * depth
    return (f'<!DOCTYPE html>\n<html lang="en">\n<head>\n<meta charset="utf-8">\n<title>{_e(title)}</title>\n'
            f'<link rel="stylesheet" href="{up}style.css">\n</head>\n<body>\n'
            f'<nav><a href="{up}index.html">report</a> · <a href="{up}compare.html">compare</a></nav>\n'
            f"<h1>{_e(title)}</h1>\n{body}\n</body>\n</html>\n")


def _table(header: list[str], rows: list[list[str]], id_: str = "", raw: bool = False) -> str:
    """An HTML table; cells are escaped unless `raw` (then they are HTML already)."""
    cell = (lambda c: c) if raw else _e
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "\n".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table{f" id={chr(34)}{id_}{chr(34)}" if id_ else ""}>\n<tr>{head}</tr>\n{body}\n</table>\n'


# --- SVG plots -------------------------------------------------------------------------------------------------

def _bars(groups: list[str], series: list[tuple[str, str, list[float]]], ylabel: str, ymax: float | None = None,
          width: int = 760, height: int = 260) -> str:
    """Grouped bars: one group per label, one bar per (name, colour, values) series."""
    left, top = 50, 24
    bottom = 62 + 14 * ((len(series) + 1) // 2)
    plot_w, plot_h = width - left - 10, height - bottom - top
    top_value = ymax or max([v for _, _, vs in series for v in vs] + [1e-9]) * 1.1
    n = max(len(series), 1)
    group_w = plot_w / max(len(groups), 1)
    bar_w = group_w * 0.8 / n
    parts = [f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
             'xmlns="http://www.w3.org/2000/svg">',
             f'<text x="4" y="14" font-size="11">{_e(ylabel)}</text>',
             f'<line x1="{left}" y1="{top + plot_h}" x2="{left + plot_w}" y2="{top + plot_h}" stroke="#333"/>']
    for tick in np.linspace(0, top_value, 5):
        y = top + plot_h - plot_h * tick / top_value
        parts.append(f'<text x="{left - 4}" y="{y + 4:.1f}" font-size="10" text-anchor="end">{tick:.3g}</text>'
                     f'<line x1="{left}" y1="{y:.1f}" x2="{left + plot_w}" y2="{y:.1f}" stroke="#ddd"/>')
    for g, label in enumerate(groups):
        x0 = left + g * group_w + group_w * 0.1
        for k, (name, colour, values) in enumerate(series):
            v = min(values[g], top_value)
            h = plot_h * v / top_value
            parts.append(f'<rect x="{x0 + k * bar_w:.1f}" y="{top + plot_h - h:.1f}" width="{bar_w:.1f}" '
                         f'height="{h:.1f}" fill="{colour}"><title>{_e(name)}: {_e(label)} {values[g]:.3f}'
                         '</title></rect>')
        cx = left + (g + 0.5) * group_w
        parts.append(f'<text x="{cx:.1f}" y="{top + plot_h + 12}" font-size="10" text-anchor="end" '
                     f'transform="rotate(-30 {cx:.1f} {top + plot_h + 12})">{_e(label)}</text>')
    per_row = 2 if len(series) > 2 else max(len(series), 1)  # legend entries side by side, under the labels
    for k, (name, colour, _) in enumerate(series):
        x, y = left + 350 * (k % per_row), height - 14 * ((len(series) - 1) // per_row - k // per_row + 1)
        parts.append(f'<rect x="{x}" y="{y}" width="10" height="10" fill="{colour}"/><text x="{x + 14}" y="{y + 9}" '
                     f'font-size="10">{_e(name[:60])}</text>')
    parts.append("</svg>")
    return "\n".join(parts)


def _lines(t: np.ndarray, series: list[tuple[str, str, np.ndarray]], ylabel: str, marks: list[float],
           ylim: tuple[float, float] | None = None, width: int = 760, height: int = 170) -> str:
    """Lines over time [s], one per (name, colour, values); dashed verticals at the infractions' times."""
    left, bottom, top = 50, 28, 18
    plot_w, plot_h = width - left - 10, height - bottom - top
    if not len(t):
        return '<p class="note">no frames</p>'
    t0, t1 = float(t[0]), max(float(t[-1]), float(t[0]) + 1e-6)
    values = np.concatenate([v for _, _, v in series]) if series else np.zeros(1)
    lo, hi = ylim or (float(np.nanmin(values)), float(np.nanmax(values)))
    hi = hi if hi > lo else lo + 1.0

    def xy(ts, vs) -> str:
        xs = left + plot_w * (np.asarray(ts) - t0) / (t1 - t0)
        ys = top + plot_h - plot_h * (np.clip(vs, lo, hi) - lo) / (hi - lo)
        return " ".join(f"{x:.1f},{y:.1f}" for x, y in zip(xs, ys))

    parts = [f'<svg class="plot" width="{width}" height="{height}" viewBox="0 0 {width} {height}" '
             'xmlns="http://www.w3.org/2000/svg">',
             f'<rect x="{left}" y="{top}" width="{plot_w}" height="{plot_h}" fill="none" stroke="#bbb"/>',
             f'<text x="4" y="12" font-size="11">{_e(ylabel)}</text>',
             f'<text x="{left - 4}" y="{top + 8}" font-size="10" text-anchor="end">{hi:.3g}</text>',
             f'<text x="{left - 4}" y="{top + plot_h}" font-size="10" text-anchor="end">{lo:.3g}</text>',
             f'<text x="{left}" y="{height - 6}" font-size="10">{t0:.0f} s</text>',
             f'<text x="{left + plot_w}" y="{height - 6}" font-size="10" text-anchor="end">{t1:.0f} s</text>']
    for m in marks:
        x = left + plot_w * (m - t0) / (t1 - t0)
        parts.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + plot_h}" stroke="#d62728" '
                     'stroke-dasharray="3,3"/>')
    for k, (name, colour, v) in enumerate(series):
        parts.append(f'<polyline fill="none" stroke="{colour}" stroke-width="1.3" points="{xy(t, v)}"/>')
        parts.append(f'<text x="{left + 8 + 110 * k}" y="{top + 12}" font-size="10" fill="{colour}">{_e(name)}</text>')
    parts.append("</svg>")
    return "\n".join(parts)


def _map(lanes: list[tuple[np.ndarray, float]], route: np.ndarray, driven: np.ndarray, infractions: list[dict],
         size: int = 560) -> str:
    """The town's lanes (grey), the planned route (blue), the driven path (black) and numbered infractions."""
    pts = np.concatenate([route, driven] if len(driven) else [route])
    lo, hi = pts.min(axis=0) - 30.0, pts.max(axis=0) + 30.0
    span = float(max(hi - lo))
    scale = size / span

    def path(p: np.ndarray) -> str:
        q = (p - lo) * scale
        return " ".join(f"{x:.1f},{size - y:.1f}" for x, y in q)

    parts = [f'<svg class="map" width="{size}" height="{size}" viewBox="0 0 {size} {size}" '
             'xmlns="http://www.w3.org/2000/svg">', f'<rect width="{size}" height="{size}" fill="#fafafa"/>']
    for lane, lane_width in lanes:
        if ((lane >= lo) & (lane <= lo + span)).all(axis=1).any():
            parts.append(f'<polyline fill="none" stroke="#dedede" stroke-width="{max(lane_width * scale, 1.0):.1f}" '
                         f'points="{path(lane[::2] if len(lane) > 4 else lane)}"/>')
    parts.append(f'<polyline class="route" fill="none" stroke="#1f77b4" stroke-width="4" opacity="0.5" '
                 f'points="{path(route[::3])}"/>')
    if len(driven):
        parts.append(f'<polyline class="driven" fill="none" stroke="#111" stroke-width="1.5" points="{path(driven)}"/>')
        sx, sy = (driven[0] - lo) * scale
        parts.append(f'<circle cx="{sx:.1f}" cy="{size - sy:.1f}" r="5" fill="#2ca02c"><title>start</title></circle>')
    for k, inf in enumerate(infractions, 1):
        x, y = (np.array([inf["x"], inf["y"]]) - lo) * scale
        colour = KIND_COLOURS.get(inf["kind"], "#d62728")
        parts.append(f'<g class="infraction"><circle cx="{x:.1f}" cy="{size - y:.1f}" r="6" fill="{colour}" '
                     f'stroke="#fff"><title>{k}: {_e(inf["kind"])} t={inf["time"]:.1f} s</title></circle>'
                     f'<text x="{x + 7:.1f}" y="{size - y - 6:.1f}" font-size="11">{k}</text></g>')
    bar = 100.0 * scale
    parts.append(f'<line x1="10" y1="{size - 10}" x2="{10 + bar:.1f}" y2="{size - 10}" stroke="#333" '
                 f'stroke-width="2"/><text x="10" y="{size - 14}" font-size="10">100 m</text></svg>')
    return "\n".join(parts)


# --- one route -------------------------------------------------------------------------------------------------

class _Towns:
    """The towns' lanes (world polylines), from their static maps; None where a town's map cannot be built here."""

    def __init__(self):
        self._lanes: dict[str, list[tuple[np.ndarray, float]] | None] = {}

    def lanes(self, simulator: str, town: str) -> list[tuple[np.ndarray, float]] | None:
        """(centre polyline, width [m]) of every lane of the town."""
        if town not in self._lanes:
            from promptdrive.collector.backends.base import make_backend
            from promptdrive.collector.towns import TOWNS

            try:
                backend = make_backend(simulator)
                backend.prepare(TOWNS[town])
                roadmap = backend.roadmap(TOWNS[town])
                self._lanes[town] = [(np.asarray(lane.centre, float), float(lane.width)) for lane in roadmap.lanes]
            except (KeyError, ImportError, OSError, subprocess.CalledProcessError):
                self._lanes[town] = None  # a town of another version, or no simulator here: the page says so
        return self._lanes[town]


def _bev_png(range_cm: np.ndarray, lidar) -> bytes:
    import cv2

    from promptdrive.collector.sensors.codecs import bev_picture

    ok, png = cv2.imencode(".png", bev_picture(range_cm, lidar, size=256))
    return png.tobytes()


def _route_page(ev: Evaluation, record: dict, towns: _Towns, page_dir: Path, report_root: Path) -> tuple[str, str]:
    """The route's page (HTML), to be written into `page_dir` (its log is linked from there), and a note for the
    index ("" when its log was read)."""
    rid = record["route_id"]
    log_path = ev.folder / record["log"] if record.get("log") else None
    s = record["scores"]
    head = _table(["status", "DS", "RC", "IS", "town", "seed", "traffic seed", "density", "weather", "driven [m]",
                   "route [m]", "agent calls", "latency p50 / p95 [ms]"],
                  [[record["status"], f"{s['score_composed']:.2f}", f"{s['score_route']:.2f}",
                    f"{s['score_penalty']:.3f}", record["town"], record["seed"], record["traffic_seed"],
                    record["density"], record["weather"], f"{record['driven_m']:.1f}",
                    f"{record['meta']['route_length']:.1f}", record.get("agent_calls", 0),
                    f"{record.get('agent_latency_p50_ms') or 0:.1f} / {record.get('agent_latency_p95_ms') or 0:.1f}"]],
                  id_="route-scores")
    if record.get("failure"):
        head += f'<p class="failure">failure: {_e(record["failure"])}</p>\n'
    title = f"{ev.method}: {rid}"
    if log_path is None or not log_path.is_file():
        note = f"log missing: {record.get('log') or '(none recorded)'}"
        body = head + f'<p class="note missing">{_e(note)}: no map, plots or pictures for this route.</p>'
        return _page(title, body, depth=2), note
    try:
        log = RouteLog(log_path)
        frames = list(log.frames(sensors=False))
        answers = log.agent_answers()
    except LogError as e:
        note = f"log unreadable: {e.problem}"
        return _page(title, head + f'<p class="note missing">{_e(note)}</p>', depth=2), note
    log_link = os.path.relpath(log_path, page_dir)
    parts = [head, f'<p>log: <a class="log" href="{_e(log_link)}">{_e(record["log"])}</a> (open it in Foxglove with '
             f'<a href="../../foxglove-layout.json">the layout</a>: Layouts → Import from file)</p>']
    infractions = sorted(log.infractions, key=lambda i: i["time"])
    t = np.array([f.time for f in frames])
    driven = np.array([[f.ego.x, f.ego.y] for f in frames]).reshape(-1, 2)
    lanes = towns.lanes(log.metadata["simulator"], log.route.town)
    parts.append("<h2>Map</h2>")
    if lanes is None:
        parts.append(f'<p class="note">the map of {_e(log.route.town)} could not be built here: the route and the '
                     "driven path only</p>")
    parts.append(_map(lanes or [], np.asarray(log.route.dense, float), driven, infractions))
    marks = [i["time"] for i in infractions]
    parts.append("<h2>Over time</h2>")
    parts.append(_lines(t, [("speed [m/s]", "#1f77b4", np.array([f.ego.speed for f in frames])),
                            ("speed limit", "#aaaaaa", np.array([f.ego.speed_limit for f in frames]))],
                        "speed [m/s]", marks))
    parts.append(_lines(t, [("steer", "#9467bd", np.array([f.ego.steer for f in frames])),
                            ("throttle", "#2ca02c", np.array([f.ego.throttle for f in frames])),
                            ("brake", "#d62728", np.array([f.ego.brake for f in frames]))],
                        "applied controls", marks, ylim=(-1.0, 1.0)))
    parts.append(_lines(t, _scores_over_time(frames, infractions, log.route.length), "RC [%], IP × 100 and DS "
                        "(collisions, lights, stop signs; the outside-lanes share applies at the end)", marks,
                        ylim=(0.0, 100.0)))
    latency = [answers.get(f.log_time_ns, {}).get("latency_ms") for f in frames]
    if any(v for v in latency):
        parts.append(_lines(t, [("agent latency [ms]", "#ff7f0e", np.array([v or 0.0 for v in latency]))],
                            "the agent's last call [ms]", marks))
    parts.append(_answers(frames, answers))
    parts.append(_infractions(log, frames, ev, record, infractions, report_root))
    return _page(title, "\n".join(parts), depth=2), ""


def _scores_over_time(frames, infractions: list[dict], length: float) -> list:
    rc = np.array([min(100.0, 100.0 * f.plan.progress_m / max(length, 1.0)) for f in frames])
    penalties = [(i["time"], PENALTY[i["kind"]]) for i in infractions if i["kind"] in PENALTY]
    ip = np.array([100.0 * float(np.prod([p for ti, p in penalties if ti <= f.time] or [1.0])) for f in frames])
    return [("RC", "#1f77b4", rc), ("IP × 100", "#d62728", ip), ("DS", "#111111", rc * ip / 100.0)]


def _answers(frames, answers: dict) -> str:
    """The LM's answers where the text changes, with its re-queries and parse failures."""
    rows, last = [], None
    for f in frames:
        a = answers.get(f.log_time_ns)
        if not a or not a.get("text") or a["text"] == last:
            continue
        last = a["text"]
        rows.append([f"{f.time:.1f}", a.get("requeries", 0), "yes" if a.get("parse_failed") else "",
                     "yes" if a.get("uncertainty_triggered") else "", a["text"]])
    if not rows:
        return ""
    shown = rows[:MAX_ANSWERS]
    more = f"<p class='note'>{len(rows) - len(shown)} more answers in the log</p>" if len(rows) > len(shown) else ""
    return "<h2>The LM's answers</h2>\n" + _table(["t [s]", "re-queries", "unparsed", "asked to correct", "answer"],
                                                   shown, id_="answers") + more


def _infractions(log: RouteLog, frames, ev: Evaluation, record: dict, infractions: list[dict],
                 report_root: Path) -> str:
    """Each infraction with the camera and the LiDAR's bird's-eye view at it and BEFORE_S before (from the log)."""
    if not infractions:
        return "<h2>Infractions</h2>\n<p>none</p>"
    shown = infractions[:MAX_SHOWN_INFRACTIONS]
    wanted: set[int] = set()  # the log times [ns] of the frames pictured
    times = []
    frame_times = [(f.log_time_ns, f.time) for f in frames]
    for inf in shown:
        pair = []
        for at in (inf["time"] - BEFORE_S, inf["time"]):
            best = min(frame_times, key=lambda ft: (abs(ft[1] - at), ft[0])) if frame_times else None
            pair.append(best)
            if best is not None:
                wanted.add(best[0])
        times.append(pair)
    pictures: dict[int, tuple[str | None, str | None]] = {}
    lidar = None
    if "lidar" in log.sensors:
        from promptdrive.collector.sensors.codecs import LidarSpec

        lidar = LidarSpec.from_calibration(log.sensors["lidar"])
    img_dir = report_root / "img" / ev.slug
    if log.has_sensors:
        img_dir.mkdir(parents=True, exist_ok=True)
        for log_time, jpeg, range_cm in log.sensor_frames():
            if log_time not in wanted:
                continue
            stem = f"{record['route_id']}-{log_time // 1_000_000}ms"
            cam = lid = None
            if jpeg is not None:
                (img_dir / f"{stem}-camera.jpg").write_bytes(jpeg)
                cam = f"../../img/{ev.slug}/{stem}-camera.jpg"
            if range_cm is not None and lidar is not None:
                (img_dir / f"{stem}-lidar.png").write_bytes(_bev_png(range_cm, lidar))
                lid = f"../../img/{ev.slug}/{stem}-lidar.png"
            pictures[log_time] = (cam, lid)
    parts = ["<h2>Infractions</h2>"]
    if not log.has_sensors:
        parts.append('<p class="note">this route was evaluated without sensors (--sensors none): no camera or LiDAR '
                     "pictures</p>")
    for k, (inf, pair) in enumerate(zip(shown, times), 1):
        who = f" with {inf['actor_class']} {inf['actor_id']}" if inf.get("actor_id") else ""
        detail = f": {inf['detail']}" if inf.get("detail") else ""
        parts.append(f'<div class="infraction" id="infraction-{k}"><h3>{k}. {_e(inf["kind"])}{_e(who)} at '
                     f't = {inf["time"]:.1f} s (x {inf["x"]:.1f}, y {inf["y"]:.1f}){_e(detail)}</h3>')
        for label, frame in zip((f"{BEFORE_S:.0f} s before", "at it"), pair):
            if frame is None or frame[0] not in pictures:
                continue
            cam, lid = pictures[frame[0]]
            figs = "".join(f'<figure><img src="{_e(src)}" alt="{_e(what)} {_e(label)}"><figcaption>{_e(what)}, '
                           f'{_e(label)} (t = {frame[1]:.1f} s)</figcaption></figure>'
                           for what, src in (("camera", cam), ("LiDAR bird's-eye view", lid)) if src)
            parts.append(f'<div class="frames">{figs}</div>')
        parts.append("</div>")
    if len(infractions) > len(shown):
        parts.append(f'<p class="note">{len(infractions) - len(shown)} more infractions: see the log</p>')
    return "\n".join(parts)


# --- the index and the comparison ------------------------------------------------------------------------------

def _passes(record: dict) -> bool:
    """Bench2Drive's success, the table's success %: the route completed without an infraction."""
    return record["status"] == "Perfect"


def _index(evals: list[Evaluation], notes: dict[tuple[str, str], str]) -> str:
    labels = [f"{e.method} ({e.slug})" for e in evals]
    rows = rows_of([e.data for e in evals])
    parts = [f"<p>{len(evals)} evaluation(s) of <b>{_e(evals[0].data['promptdrive']['benchmark'])}</b> v"
             f"{_e(evals[0].data['promptdrive']['benchmark_version'])} (checksum "
             f"{_e(evals[0].data['promptdrive']['benchmark_checksum'])}). DS, RC and IS: mean ± std over the seeds; "
             "infractions per km of completed route, as the leaderboard counts them.</p>",
             "<h2>Table I</h2>", _table(["evaluation", *COLUMNS], [[e.slug, *(r[c] for c in COLUMNS)]
                                                               for e, r in zip(evals, rows)], id_="table-main")]
    towns = sorted({t for e in evals for t in e.data["_checkpoint"]["global_record"]["per_town"]})
    per_town = [[e.data["_checkpoint"]["global_record"]["per_town"].get(t, {}).get("score_composed", 0.0)
                 for t in towns] for e in evals]
    parts += ["<h2>Driving score per town</h2>",
              _table(["evaluation", *towns],
                     [[label, *(f"{v:.2f}" for v in vs)] for label, vs in zip(labels, per_town)], id_="table-towns"),
              _bars(towns, [(label, e.colour, vs) for label, e, vs in zip(labels, evals, per_town)], "DS", 100.0)]
    kinds, abilities = ability_rows([e.data for e in evals])
    if kinds:
        rates = [[(e.data["_checkpoint"]["global_record"].get("abilities", {}).get(k) or {}).get("rate", 0.0) * 100
                  for k in kinds] for e in evals]
        parts += ["<h2>Abilities</h2>", "<p>Encounters passed without an infraction inside their window "
                  "(docs/evaluation.md).</p>",
                  _table(["evaluation", *(ABILITY_LABELS[k] for k in kinds)],
                         [[label, *(a[k] for k in kinds)] for label, a in zip(labels, abilities)],
                         id_="table-abilities"),
                  _bars([ABILITY_LABELS[k] for k in kinds],
                        [(label, e.colour, vs) for label, e, vs in zip(labels, evals, rates)], "passed [%]", 100.0)]
    names = list(LEADERBOARD_NAMES.values())
    per_km = [[e.data["_checkpoint"]["global_record"]["infractions"].get(n, 0.0) for n in names] for e in evals]
    parts += ["<h2>Infractions per km</h2>",
              _table(["evaluation", *names], [[label, *(f"{v:.3f}" for v in vs)] for label, vs in zip(labels, per_km)],
                     id_="table-infractions"),
              _bars(names, [(label, e.colour, vs) for label, e, vs in zip(labels, evals, per_km)], "per km")]
    for e in evals:
        parts.append(f'<h2 id="eval-{_e(e.slug)}">{_e(e.method)} ({_e(e.slug)}): every route</h2>')
        rows = []
        for r in sorted(e.records, key=lambda r: (r["index"], r["seed"])):
            note = notes.get((e.slug, r["route_id"]), "")
            rows.append([f'<a href="routes/{_e(e.slug)}/{_e(r["route_id"])}.html">{_e(r["route_id"])}</a>',
                         _e(r["town"]), _e(r["seed"]), _e(r["status"]), f"{r['scores']['score_composed']:.2f}",
                         f"{r['scores']['score_route']:.2f}", f"{r['scores']['score_penalty']:.3f}",
                         _e(sum(r["infraction_counts"].values())), f'<span class="note">{_e(note)}</span>'])
        parts.append(_table(["route", "town", "seed", "status", "DS", "RC", "IS", "infractions", "note"], rows,
                            id_=f"routes-{e.slug}", raw=True))
    return _page("PromptDrive evaluation report", "\n".join(parts))


def _compare(evals: list[Evaluation]) -> str:
    if len(evals) < 2:
        return _page("Route by route", "<p>One evaluation: nothing to compare (give pd-eval report two or more).</p>")
    by_eval = [{r["route_id"]: r for r in e.records} for e in evals]
    ids = sorted(set().union(*by_eval), key=lambda rid: (int(rid.split("_")[1]), rid))
    rows = []
    for rid in ids:
        cells = [_e(rid)]
        for e, recs in zip(evals, by_eval):
            r = recs.get(rid)
            if r is None:
                cells.append('<span class="note">not run</span>')
                continue
            cls = "pass" if _passes(r) else "fail"
            cells.append(f'<a class="{cls}" href="routes/{_e(e.slug)}/{_e(rid)}.html">'
                         f'{r["scores"]["score_composed"]:.1f} {"✓" if cls == "pass" else "✗"}</a>')
        rows.append(cells)
    parts = ["<p>DS per route and seed; ✓ a success (completed without an infraction, as the success rate counts "
             "it), ✗ not (an infraction, or blocked, timed out, deviated or crashed).</p>",
             _table(["route", *(f"{e.method} ({e.slug})" for e in evals)], rows, id_="compare-matrix", raw=True)]
    for i, a in enumerate(evals):
        for j, b in enumerate(evals):
            if i == j:
                continue
            only = [rid for rid in ids if rid in by_eval[i] and rid in by_eval[j] and _passes(by_eval[i][rid])
                    and not _passes(by_eval[j][rid])]
            parts.append(f"<h2>{_e(a.method)} ({_e(a.slug)}) passes, {_e(b.method)} ({_e(b.slug)}) fails: "
                         f"{len(only)}</h2>")
            parts.append("<p>" + (", ".join(f'<a href="routes/{_e(b.slug)}/{_e(rid)}.html">{_e(rid)}</a> '
                                            f'({_e(by_eval[j][rid]["status"])})' for rid in only) or "none") + "</p>")
    return _page("Route by route", "\n".join(parts))


STYLE = """body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1400px; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em; font-size: 13px; }
td, th { border: 1px solid #ccc; padding: 3px 6px; text-align: left; vertical-align: top; }
th { background: #f0f0f0; }
.note { color: #777; }
.missing { color: #b00; }
.failure { color: #b00; }
a.pass { color: #1a7f1a; }
a.fail { color: #b00; font-weight: bold; }
.frames { display: flex; gap: 8px; flex-wrap: wrap; }
figure { margin: 0; }
figure img { height: 160px; border: 1px solid #ccc; }
figcaption { font-size: 12px; color: #555; }
svg.plot, svg.map { display: block; margin: 0.4em 0; }
nav { font-size: 13px; margin-bottom: 0.5em; }
"""


def _slugs(folders: list[Path]) -> list[str]:
    out = []
    for f in folders:
        name = "".join(c if c.isalnum() or c in "-_.+" else "_" for c in Path(f).resolve().name) or "evaluation"
        slug, k = name, 2
        while slug in out:
            slug, k = f"{name}-{k}", k + 1
        out.append(slug)
    return out


def report(evals: list[Path], out: Path, quiet: bool = False) -> Path:
    """Write the report of `evals` into `out` (claimed by the caller), whole or not at all; returns index.html."""
    data = load_results(evals)
    benches = {(d["promptdrive"]["benchmark"], d["promptdrive"]["benchmark_checksum"]) for d in data}
    if len(benches) > 1:
        raise BadValue("pd-eval report: the evaluations are of different benchmarks ("
                       + ", ".join(f"{b} {c}" for b, c in sorted(benches)) + "); a report compares one benchmark")
    evaluations = [Evaluation(Path(f).resolve(), s, d, PALETTE[k % len(PALETTE)])
                   for k, (f, s, d) in enumerate(zip(evals, _slugs(evals), data))]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))  # a new name, never someone's folder
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o777 & ~umask)  # mkdtemp's is 0700: the report is to be shared
    towns = _Towns()
    notes: dict[tuple[str, str], str] = {}
    total = sum(len(e.records) for e in evaluations)
    try:
        with tqdm(total=total, unit="route", desc="pd-eval report", disable=quiet, dynamic_ncols=True) as bar:
            for e in evaluations:
                (tmp / "routes" / e.slug).mkdir(parents=True)
                for r in sorted(e.records, key=lambda r: (r["index"], r["seed"])):
                    page, note = _route_page(e, r, towns, out / "routes" / e.slug, tmp)
                    (tmp / "routes" / e.slug / f"{r['route_id']}.html").write_text(page)
                    if note:
                        notes[(e.slug, r["route_id"])] = note
                    bar.update(1)
        (tmp / "index.html").write_text(_index(evaluations, notes))
        (tmp / "compare.html").write_text(_compare(evaluations))
        (tmp / "style.css").write_text(STYLE)
        layout = resources.files("promptdrive.collector").joinpath("foxglove-layout.json").read_bytes()
        (tmp / "foxglove-layout.json").write_bytes(layout)
        write_atomic(tmp / REPORT_FILE, json.dumps({
            "written_by": WRITTEN_BY, "benchmark": data[0]["promptdrive"]["benchmark"],
            "evaluations": [{"slug": e.slug, "method": e.method,
                             "results_sha256": e.data["promptdrive"].get("results_sha256")} for e in evaluations],
            "notes": [f"{slug}/{rid}: {n}" for (slug, rid), n in sorted(notes.items())]}, indent=1) + "\n")
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    # Swap the finished report in: an older report there goes only once the new one is whole.
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.replace(out, old / "report")
        os.replace(tmp, out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out)
    return out / "index.html"
