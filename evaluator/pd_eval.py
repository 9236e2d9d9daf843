"""pd-eval: closed-loop driving scores of any agent on versioned benchmarks, and tables of them.

    pd-eval run --agent expert --bench smoke --seeds 2 --out evals/expert
    pd-eval run --agent driver --ckpt ckpt/driver --bench long --out evals/driver      # 3 seeds by default
    pd-eval run --agent lm --ckpt ckpt/lm --bench smoke --out evals/lm                  # the LM drives
    pd-eval run --agent mylab.agents:MyAgent --bench short --out evals/mine              # any class
    pd-eval run --agent rule --bench long --out evals/rule  # a sensor-only floor (+lights: lamps, +signs: and plates)
    pd-eval run --agent expert-waypoints --bench long --out evals/ceil  # privileged: the controller's ceiling
    pd-eval run --agent planner --ckpt ckpt/planner --bench long --out evals/plant  # privileged: the learning ceiling
    pd-eval run --agent driver+guard --ckpt ckpt/driver --bench long --out evals/guard  # + the floor's LiDAR brake
    pd-eval table evals/*                                                                # Table I shaped
    pd-eval report evals/* --out report                # a web page: every route, its map, plots, infractions
    pd-eval offline --data corpora/x --ckpt ckpt/driver                                  # open-loop metrics
    pd-eval offline --data corpora/x --ckpt ckpt/lm                                      # the LM's parse rate
    pd-eval benchmarks                                                                   # what each holds

Running the same `run` command again resumes a killed evaluation.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace
from pathlib import Path

from promptdrive.common.errors import BadValue, PromptDriveError, interrupted_status, stop_on_sigterm
from promptdrive.common.memory import keep_freed_memory
from promptdrive.common.outputs import claim_output, claim_output_file
from promptdrive.common.storage import location

from .benchmarks import BENCHMARKS


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pd-eval", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="evaluate an agent closed-loop",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--agent", required=True, help="expert | rule | rule+lights | rule+signs (sensor-only floors) | "
                   "expert-waypoints (privileged: the expert's plan through the waypoint controller) | planner "
                   "(privileged: the object-level planner on the perception ground truth) | driver | driver+guard "
                   "(the driver's plan slowed by a hand-written safety layer: the floors' LiDAR brake, lamps and "
                   "plates) | lm | driver+lm | module:Class")
    r.add_argument("--ckpt", default=None, help="driver, driver+guard, driver+lm / lm / planner: a pd-train "
                   "driver / lm / planner --out folder")
    r.add_argument("--lm-ckpt", default=None, help="driver+lm: the pd-train lm --out folder that corrects the driver")
    r.add_argument("--uncertainty-threshold", type=float, default=0.5, help="driver+lm: the LM corrects the "
                   "driver where its uncertainty head (sigmoid) reaches this")
    r.add_argument("--bench", default="smoke", help=f"benchmark: {' | '.join(BENCHMARKS)}")
    r.add_argument("--seeds", type=int, default=3, help="evaluation seeds (the traffic changes, the routes do not)")
    r.add_argument("--out", type=Path, required=True, help="results.json and the logs of the evaluated routes")
    r.add_argument("--workers", type=int, default=1, help="worker processes, one simulator (and agent) each")
    r.add_argument("--engine", default="pool", help="where routes run: pool (local processes) | ray (Ray tasks; "
                   "pip install 'promptdrive[ray]'); the results are the same")
    r.add_argument("--ray-address", default=None, help="with --engine ray: the cluster (host:port or auto; "
                   "default: a local Ray of --workers CPUs)")
    r.add_argument("--agent-hz", type=float, default=10.0, help="agent calls per simulated second (controls held "
                   "in between; the simulation ticks at 20 Hz)")
    r.add_argument("--agent-timeout", type=float, default=30.0, help="seconds an agent call may take before its "
                   "route fails (0: no limit)")
    r.add_argument("--sensors", default="all", help="sensors the agent gets: none | camera | lidar | all")
    r.add_argument("--limit", type=int, default=0, help="evaluate only the benchmark's first N routes (a quick "
                   "check; recorded in the results)")
    r.add_argument("--device", default="cpu", help="driver: torch device")
    r.add_argument("--templates", default=None, help="lm, driver+lm: the template folder the LM's corpus was "
                   "described with (default: the shipped prompts/; a checkpoint trained on others is refused)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    t = sub.add_parser("table", help="Table I / II shaped Markdown and CSV of evaluations")
    t.add_argument("evals", type=Path, nargs="+", help="pd-eval run --out folders")
    t.add_argument("--csv", type=Path, default=None, help="also write the table as CSV here")
    t.add_argument("--plots", type=Path, default=None, help="also save plots here (per-town DS, infractions per km)")
    o = sub.add_parser("offline", help="open-loop metrics of a driver checkpoint on a corpus split, beside the "
                       "trivial baselines; of an lm checkpoint: its parse rate and per-field number error",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    o.add_argument("--data", type=location, required=True, help="a corpus folder (pd-describe --out), or "
                   "s3://bucket/prefix")
    o.add_argument("--ckpt", required=True, help="a pd-train driver or lm --out folder")
    o.add_argument("--split", default="validation", help="train | validation | test")
    o.add_argument("--max-rows", type=int, default=0, help="rows evaluated at most (0: the whole split; 64 for an lm)")
    o.add_argument("--json", type=Path, default=None, help="also write the metrics here")
    o.add_argument("--device", default="cpu")
    rp = sub.add_parser("report", help="a static web site over evaluations of one benchmark: Table I, abilities, "
                        "every route with its map, plots and the camera and LiDAR at each infraction")
    rp.add_argument("evals", type=Path, nargs="+", help="pd-eval run --out folders (of one benchmark)")
    rp.add_argument("--out", type=Path, required=True, help="the report's folder (open its index.html)")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    c = sub.add_parser("corrections", help="Table II per route: what driver+lm's corrections changed against the "
                       "driver alone (corrections, against the expert, infractions avoided and caused)")
    c.add_argument("driver", type=Path, help="the pd-eval run --out of --agent driver")
    c.add_argument("corrected", type=Path, help="the pd-eval run --out of --agent driver+lm with the same driver")
    c.add_argument("--md", type=Path, default=None, help="also write the table here")
    sub.add_parser("benchmarks", help="list the benchmarks")
    return p


MAX_SEEDS = 1000  # evaluation seeds at most (each one drives every route once more)
SENSOR_AGENTS = ("driver", "driver+guard", "lm", "driver+lm")  # the built-in agents that read the camera and the LiDAR


def _checkpoint_kind(ckpt: str) -> str | None:
    """"driver" or "lm" from the newest checkpoint's state.json (None when there is none: the loader says so)."""
    from promptdrive.trainer import checkpoint

    path = checkpoint.latest(ckpt)
    return checkpoint.read_state(path).get("kind") if path is not None else None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()
    keep_freed_memory()  # torch's batch tensors: a third of a forward pass was page faults
    try:
        if args.command == "benchmarks":
            for b in BENCHMARKS.values():
                print(f"{b.name:<8} v{b.version}  {len(b.routes):>2} routes  checksum {b.checksum}  {b.description}")
            return 0
        if args.command == "offline":
            from promptdrive.trainer.devices import check_device

            check_device(args.device)
            if args.max_rows < 0:
                raise BadValue(f"--max-rows must be 0 (the whole split) or more, got {args.max_rows}")
            from .offline import (format_lm_offline, format_offline, is_offline_json, lm_offline_metrics,
                                  offline_metrics, write_offline)

            json_path = None if args.json is None else claim_output_file(
                args.json, {"corpus (--data)": args.data, "checkpoint folder (--ckpt)": args.ckpt}, "--json",
                ours=is_offline_json)
            if _checkpoint_kind(args.ckpt) == "lm":  # generation is slow: 64 rows unless asked
                result = lm_offline_metrics(args.ckpt, args.data, args.split, args.max_rows or 64, args.device)
                print(format_lm_offline(result))
            else:
                result = offline_metrics(args.ckpt, args.data, args.split, args.max_rows, args.device)
                print(format_offline(result))
            if json_path is not None:
                write_offline(result, json_path)
            return 0
        if args.command == "table":
            from .table import PLOTS, is_table_csv, plot, table

            inputs = {f"evaluation {e}": e for e in args.evals}
            csv_path = None if args.csv is None else claim_output_file(args.csv, inputs, "--csv", ours=is_table_csv)
            if args.plots is not None:
                claim_output(args.plots, PLOTS, inputs, flag="--plots")
            print(table(args.evals, csv_path))
            if args.plots is not None:
                for path in plot(args.evals, args.plots):
                    print(f"wrote {path}", file=sys.stderr)
            return 0
        if args.command == "corrections":
            from promptdrive.common.outputs import write_atomic

            from .corrections import HEADER, compare, markdown

            inputs = {"evaluation (driver)": args.driver, "evaluation (driver+lm)": args.corrected}
            md_path = None if args.md is None else claim_output_file(
                args.md, inputs, "--md", ours=lambda path: path.read_text(errors="replace").startswith(HEADER))
            text = markdown(*compare(args.driver, args.corrected))
            print(text, end="")
            if md_path is not None:
                write_atomic(md_path, text)
            return 0
        if args.command == "report":
            from .report import REPORT, report

            out = claim_output(args.out, REPORT, {f"evaluation {e}": e for e in args.evals})
            print(f"report: {report(args.evals, out, args.quiet)}")
            return 0
        return _run(args)
    except PromptDriveError as e:
        print(f"pd-eval: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print("\npd-eval: interrupted; the routes evaluated so far are in results.json, and the same command "
              "resumes", file=sys.stderr)
        return interrupted_status(e)


def _run(args) -> int:
    from .agents import AgentSpec, check_spec
    from .run import RESULTS_FILE, evaluate, seed_std

    if args.bench not in BENCHMARKS:
        raise BadValue(f"--bench {args.bench!r}: expected one of {', '.join(BENCHMARKS)}")
    if args.seeds < 1:
        raise BadValue(f"--seeds must be at least 1, got {args.seeds}")
    if args.workers < 1:
        raise BadValue(f"--workers must be at least 1, got {args.workers}")
    if not args.agent_hz > 0 or args.agent_hz > 20:
        raise BadValue(f"--agent-hz must be in (0, 20] (the simulation's rate), got {args.agent_hz}")
    if not math.isfinite(args.agent_timeout) or args.agent_timeout < 0:
        raise BadValue(f"--agent-timeout must be a finite number of seconds ≥ 0 (0: no limit), got "
                       f"{args.agent_timeout}")
    if args.seeds > MAX_SEEDS:
        raise BadValue(f"--seeds must be at most {MAX_SEEDS}, got {args.seeds}")
    if args.sensors == "none" and args.agent in SENSOR_AGENTS:
        raise BadValue(f"--agent {args.agent} reads the camera and the LiDAR: --sensors none gives it neither "
                       "(expected all)")
    if not 0.0 <= args.uncertainty_threshold <= 1.0:
        raise BadValue(f"--uncertainty-threshold {args.uncertainty_threshold}: must be in [0, 1]")
    spec = AgentSpec(args.agent, args.ckpt, args.device, args.lm_ckpt if args.agent == "driver+lm" else None,
                     args.uncertainty_threshold if args.agent == "driver+lm" else 0.5, args.templates)
    if spec.device != "cpu":  # only a model's agent uses it, and torch is then installed
        from promptdrive.trainer.devices import check_device

        check_device(spec.device)
    check_spec(spec)
    bench = BENCHMARKS[args.bench]
    if not 0 <= args.limit <= len(bench.routes):
        raise BadValue(f"--limit must be 0 to {len(bench.routes)} (the routes of {bench.name}), got {args.limit}")
    if args.limit:
        bench = replace(bench, name=f"{bench.name}[:{args.limit}]", routes=bench.routes[:args.limit])
    from promptdrive.common.engine import check_engine

    check_engine(args.engine, args.ray_address)
    results = evaluate(bench, spec, list(range(args.seeds)), args.out, args.workers,
                       args.sensors, args.agent_hz, args.agent_timeout or None, args.quiet,
                       engine=args.engine, ray_address=args.ray_address)
    g = results["_checkpoint"]["global_record"]
    m, s = g["scores_mean"], seed_std(g)
    print(f"{args.agent} on {args.bench} ({args.seeds} seeds): DS {m['score_composed']:.1f} ± "
          f"{s['score_composed']:.1f}, RC {m['score_route']:.1f} ± {s['score_route']:.1f}, IS "
          f"{m['score_penalty']:.3f} ± {s['score_penalty']:.3f}; success {100 * g['success_rate']:.0f}%; "
          f"{results['promptdrive']['wall_time_s']:.0f} s")
    print(f"results: {args.out / RESULTS_FILE}")
    print(f"logs:    {args.out / 'logs'}")
    failed = [e for e in g["meta"]["exceptions"]]
    for route, _, status in failed:
        print(f"pd-eval: {route}: {status}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
