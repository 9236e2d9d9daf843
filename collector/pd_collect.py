"""pd-collect: the rule-based expert drives routes in the simulator; one MCAP log per route and the run's index.

    pd-collect --routes 4 --out runs/demo                      # 4 SUMO routes of about 400 m
    pd-collect --routes 1000 --out runs/big --workers 2        # the full corpus
    pd-collect --sim highway --towns merge-v1,roundabout-v1 --routes 8 --out runs/hw
    pd-collect --routes 1000 --out /shared/runs/big --engine ray --ray-address auto   # on a Ray cluster

A rerun with the same flags resumes: finished routes are skipped.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .backends.base import BACKEND_NAMES, DENSITIES
from .config import CollectConfig, ConfigError
from promptdrive.common.engine import ENGINES, RAY_INSTALL, check_engine
from promptdrive.common.errors import PromptDriveError, interrupted_status, stop_on_sigterm
from .scenarios import DEFAULT_RATES, SCENARIO_KINDS
from .towns import TOWNS


def build_parser() -> argparse.ArgumentParser:
    d = CollectConfig()
    p = argparse.ArgumentParser(prog="pd-collect", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--routes", type=int, default=d.routes, help="number of routes, spread over the towns")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="run folder (logs, routes.parquet)")
    p.add_argument("--sim", default=d.simulator, help=f"simulator backend: {' | '.join(BACKEND_NAMES)}")
    p.add_argument("--towns", default="", help="comma-separated town ids (default: every town of --sim); "
                   f"known: {', '.join(TOWNS)}")
    p.add_argument("--workers", type=int, default=2, help="worker processes, one simulator each (with --engine ray "
                   "and no --ray-address: the CPUs of the local Ray)")
    p.add_argument("--engine", default="pool", help=f"where routes run: {' | '.join(ENGINES)} (Ray tasks, retried "
                   f"when their worker dies; needs {RAY_INSTALL}); the logs are the same")
    p.add_argument("--ray-address", default=None, help="with --engine ray: the cluster to run on (host:port, or auto "
                   "for the one this machine belongs to; the cluster's CPUs decide how many routes run at once); "
                   "default: a local Ray started and stopped by this run. --out must be a path every node shares")
    p.add_argument("--seed", type=int, default=d.seed, help="seed of the run; the same seed gives the same logs")
    p.add_argument("--route-length", type=float, default=d.route_length, help="mean route length [m]")
    p.add_argument("--record-hz", type=float, default=d.record_hz, help="frames recorded per simulated second")
    p.add_argument("--density", default=d.density, help=f"background traffic: {' | '.join(DENSITIES)} | mixed")
    p.add_argument("--sensors", default=d.sensors, help="sensors in the logs: none | camera | lidar | all")
    p.add_argument("--viewable", action="store_true", help="also log the LiDAR as a Foxglove point cloud")
    p.add_argument("--expert", default=d.expert, help="how the expert drives: careful (up to 85%% of the limit, "
                   "curve speeds from the curvature) | paper (6.5 m/s, 4 m/s in turns)")
    p.add_argument("--scenarios", default=d.scenarios, help="scenario events: none | default | kind=rate,... in "
                   f"events per km (after default, they change its rates); kinds: {', '.join(SCENARIO_KINDS)}; "
                   f"default rates: {', '.join(f'{k}={v:g}' for k, v in DEFAULT_RATES.items())}")
    p.add_argument("--perturb", type=float, default=d.perturb, help="recovery data (DART): the share of each "
                   "route's time the executed control is perturbed in seeded 0.5-2 s episodes of steer and pedal "
                   "offsets; every label stays the expert's at the state reached")
    p.add_argument("--start-offset", type=float, default=d.start_offset, help="[m] each route starts up to this "
                   "far to the side of its lane centre (drawn per route)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no table")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()
    try:
        if args.workers < 1:
            raise ConfigError(f"--workers must be at least 1, got {args.workers}")
        check_engine(args.engine, args.ray_address)
        cpus = os.cpu_count() or 1
        if args.workers > cpus and args.ray_address is None:
            print(f"pd-collect: --workers {args.workers} capped at {cpus}, the CPUs of this machine (one simulator "
                  "per worker)", file=sys.stderr)
            args.workers = cpus
        config = CollectConfig(
            routes=args.routes, simulator=args.sim, towns=[t for t in args.towns.split(",") if t],
            seed=args.seed, route_length=args.route_length, record_hz=args.record_hz, density=args.density,
            sensors=args.sensors, viewable=args.viewable, expert=args.expert, scenarios=args.scenarios,
            perturb=args.perturb, start_offset=args.start_offset,
        )
        from .collect import collect, format_table, summarise

        rows = collect(config, args.out, args.workers, quiet=args.quiet, engine=args.engine,
                       ray_address=args.ray_address)
    except PromptDriveError as e:
        print(f"pd-collect: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print("\npd-collect: interrupted; finished routes are kept, rerun the same command to resume", file=sys.stderr)
        return interrupted_status(e)
    if not args.quiet:
        print(format_table(summarise(rows)))
    crashed = [r for r in rows if r["failure"].startswith("error")]
    for r in crashed:
        print(f"pd-collect: {r['name']} ({r['town']}) crashed: {r['failure']}", file=sys.stderr)
    print(f"logs:    {args.out / 'routes'}  ({sum(r['status'] == 'ok' for r in rows)} ok of {len(rows)} routes)")
    print(f"index:   {args.out / 'routes.parquet'}")
    print(f"summary: {args.out / 'summary.json'}")
    if crashed:
        print(f"pd-collect: {len(crashed)} of {len(rows)} routes crashed (no log); rerun the same command to try "
              "them again", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
