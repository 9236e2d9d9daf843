"""Ability scores: Bench2Drive's multi-ability view on this project's scenario events and junctions.

An encounter is a scenario event the route played (its actor appeared) or a junction of a kind below that the car
reached; it passes when no infraction of any kind happened inside its window. An ability's score is the share of
its encounters passed. Windows (simulation time):
- a scenario event: from its actor's appearance to the event's end (its actor gone; the route's end if never);
- a junction: from when the car comes JUNCTION_APPROACH_M before its entry to JUNCTION_CLEAR_M past its exit (the
  route's end if it never gets there). Kinds: signalised (a traffic light at its entry), stop sign, and unprotected
  left (a left turn through a junction with neither).
"""

from __future__ import annotations

import json

import numpy as np

from promptdrive.collector.reader import RouteLog
from promptdrive.collector.routes import COMMAND_LEAD, DENSE_SPACING
from promptdrive.collector.scenarios import SCENARIO_KINDS
from promptdrive.common.definitions import COMMANDS

JUNCTION_KINDS = ("signalised_junction", "stop_sign_junction", "unprotected_left")
ABILITIES = (*SCENARIO_KINDS, *JUNCTION_KINDS)
ABILITY_LABELS = {
    "pedestrian_crossing": "pedestrian crossing", "cyclist_crossing": "cyclist crossing",
    "parked_vehicle": "parked car", "sudden_braking": "sudden braking", "cut_in": "cut-in",
    "red_light_runner": "red-light runner", "signalised_junction": "signalised junction",
    "stop_sign_junction": "stop sign", "unprotected_left": "unprotected left",
}
JUNCTION_APPROACH_M = COMMAND_LEAD  # [m] before the entry: where the command is announced
JUNCTION_CLEAR_M = 5.0  # [m] past the exit
SIGNAL_AT_ENTRY_M = 3.0  # [m] a signal's stop line this close to a junction's entry controls it


def junctions(log: RouteLog) -> list[tuple[str, float, float]]:
    """(kind, entry s, exit s) [m along the route] of the route's junctions of an ability's kind, in route order."""
    route = log.route
    inside = np.asarray(route.in_junction, bool)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
    out = []
    for first, end in zip(edges[::2], edges[1::2]):
        s_in, s_out = first * DENSE_SPACING, (end - 1) * DENSE_SPACING
        signal = next((g for g in route.signals if abs(g.s_stop - s_in) <= SIGNAL_AT_ENTRY_M), None)
        if signal is not None:
            kind = "signalised_junction" if signal.kind == "traffic_light" else "stop_sign_junction"
        elif COMMANDS["left"] in set(np.asarray(route.command)[first:end].tolist()):
            kind = "unprotected_left"
        else:
            continue
        out.append((kind, float(s_in), float(s_out)))
    return out


def encounters(log: RouteLog) -> list[dict]:
    """Every encounter of the route (module docstring), in time order: kind, route position `s` [m], window
    `start` / `end` [s], `passed`, and the infraction kinds inside the window."""
    summary = log.summary or {}
    frames = [(f.time, f.plan.progress_m) for f in log.frames(sensors=False)]
    route_end = float(summary.get("duration_s", frames[-1][0] if frames else 0.0))
    infractions = [(float(i["time"]), i["kind"]) for i in log.infractions]

    def reached(s: float) -> float | None:
        """When the car's progress first reached s (None: it never did)."""
        return next((t for t, progress in frames if progress >= s), None)

    windows = []
    for ev in json.loads(log.metadata.get("scenarios", "[]")):
        if ev.get("start_time") is None:  # planned and never started, or skipped: nothing was met
            continue
        end = ev["end_time"] if ev.get("end_time") is not None else route_end
        windows.append((ev["kind"], float(ev["s"]), float(ev["start_time"]), float(end)))
    for kind, s_in, s_out in junctions(log):
        start = reached(s_in - JUNCTION_APPROACH_M)
        if start is None:
            continue
        end = reached(s_out + JUNCTION_CLEAR_M)
        windows.append((kind, s_in, start, route_end if end is None else end))
    out = []
    for kind, s, start, end in sorted(windows, key=lambda w: (w[2], w[0])):
        inside = sorted({k for t, k in infractions if start <= t <= end})
        out.append({"kind": kind, "s": round(s, 2), "start": round(start, 2), "end": round(end, 2),
                    "passed": not inside, "infractions": inside})
    return out


def ability_scores(records: list[dict]) -> dict:
    """Per ability with encounters: encounters, passed and their share (the records' `abilities` lists)."""
    out = {}
    for kind in ABILITIES:
        met = [e for r in records for e in r.get("abilities") or [] if e["kind"] == kind]
        if met:
            passed = sum(e["passed"] for e in met)
            out[kind] = {"encounters": len(met), "passed": passed, "rate": round(passed / len(met), 4)}
    return out
