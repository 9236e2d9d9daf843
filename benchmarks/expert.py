"""The expert's driving, measured from its logs: DS / RC, infractions per km, harsh braking (< -4 m/s²) per km,
lateral and longitudinal acceleration percentiles, and cruise speed as a share of the lane's limit.

    python benchmarks/expert.py --routes 100                  # collect 100 routes at 20 Hz (no sensors), measure
    python benchmarks/expert.py --run runs/x                  # measure an existing run (record it at --record-hz 20)
    python benchmarks/expert.py --routes 100 --expert paper   # the paper's 6.5 m/s expert
    python benchmarks/expert.py --routes 100 --scenarios none # without scenario events (the default plays them)

Harsh braking counts braking episodes (consecutive frames under -4 m/s²), so record at 20 Hz to see every tick.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from promptdrive.common.definitions import STANDING_SPEED

HARSH_DECEL = -4.0  # [m/s²]


def measure(run: Path) -> dict:
    from promptdrive.collector.reader import RouteLog

    summary = json.loads((run / "summary.json").read_text())["all"]
    km, harsh, emergencies = 0.0, 0, 0
    lat, lon, cruise = [], [], []
    causes: dict[str, int] = {}  # harsh braking episodes by the expert's cause
    scenarios: dict[str, dict[str, int]] = {}  # kind -> status -> count
    deadlocks: dict[str, int] = {}  # the expert's resolutions
    long_stands = 0  # routes that stood still for more than 30 s at a stretch
    for path in sorted((run / "routes").glob("*.mcap")):
        log = RouteLog(path)
        km += log.summary["driven_m"] / 1000
        for ev in json.loads(log.metadata.get("scenarios", "[]")):
            status = ev["status"].split(":")[0]
            scenarios.setdefault(ev["kind"], {}).setdefault(status, 0)
            scenarios[ev["kind"]][status] += 1
        for ev in json.loads(log.metadata.get("expert_events", "[]")):
            deadlocks[ev["resolution"]] = deadlocks.get(ev["resolution"], 0) + 1
        below, was_emergency = False, False
        standing, stood_long = 0.0, False
        previous_time = 0.0
        for f in log.frames(sensors=False):
            e = f.ego
            standing = standing + (f.time - previous_time) if e.speed < STANDING_SPEED else 0.0
            stood_long |= standing > 30.0
            previous_time = f.time
            lon.append(e.accel)
            lat.append(e.speed * e.yaw_rate)
            # Cruising: steady on a plain road (in a junction the lane's speed is the turn's).
            if (f.cause == "lane" and e.speed > 1.0 and abs(e.accel) < 0.5 and e.speed_limit > 0
                    and not f.affordances.in_junction):
                cruise.append(e.speed / e.speed_limit)
            hard = e.accel < HARSH_DECEL
            emergency = f.reason.startswith("emergency")
            if hard and not below:
                harsh += 1
                # The deceleration shows a tick after the brake that made it: the frame before may carry the flag.
                emergencies += emergency or was_emergency
                causes[f.cause] = causes.get(f.cause, 0) + 1
            below, was_emergency = hard, emergency
        long_stands += stood_long
    lat, lon = np.abs(np.array(lat)), np.array(lon)
    return {
        "routes": summary["routes"], "km": round(km, 2), "driving_score": summary["driving_score"],
        "route_completion": summary["route_completion"], "infractions_per_km": summary["infractions_per_km"],
        "harsh_brakes_per_km": round(harsh / max(km, 1e-9), 3),
        "harsh_brakes_per_km_outside_emergencies": round((harsh - emergencies) / max(km, 1e-9), 3),
        "harsh_brakes_by_cause": dict(sorted(causes.items())),
        "lateral_accel_p50_p95_p99": [round(float(np.percentile(lat, q)), 2) for q in (50, 95, 99)],
        "longitudinal_accel_p1_p50_p99": [round(float(np.percentile(lon, q)), 2) for q in (1, 50, 99)],
        "cruise_speed_share_of_limit_median": round(float(np.median(cruise)), 3) if cruise else None,
        "routes_standing_over_30_s": long_stands,
        "scenario_events": {k: dict(sorted(v.items())) for k, v in sorted(scenarios.items())},
        "scenario_events_played_per_km": round(sum(v.get("done", 0) + v.get("active", 0)
                                                   for v in scenarios.values()) / max(km, 1e-9), 3),
        "deadlock_resolutions": dict(sorted(deadlocks.items())),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=100)
    p.add_argument("--run", type=Path, default=None, help="measure this run instead of collecting one")
    p.add_argument("--expert", default=None, help="expert preset (default: the collector's)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenarios", default=None, help="scenario events (pd-collect --scenarios; default: the "
                   "collector's)")
    p.add_argument("--sim", default="sumo")
    args = p.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    run = args.run
    if run is None:
        from promptdrive.collector.collect import collect
        from promptdrive.collector.config import CollectConfig

        extra = {"expert": args.expert} if args.expert else {}
        if args.scenarios:
            extra["scenarios"] = args.scenarios
        run = Path(tempfile.mkdtemp(prefix="pd-bench-expert-")) / "run"
        started = time.perf_counter()
        collect(CollectConfig(routes=args.routes, seed=args.seed, sensors="none", record_hz=20.0,
                              simulator=args.sim, **extra), run,
                args.workers, quiet=True)
        print(f"collected {args.routes} routes in {time.perf_counter() - started:.0f} s into {run}")
    print(json.dumps(measure(run), indent=1))


if __name__ == "__main__":
    main()
