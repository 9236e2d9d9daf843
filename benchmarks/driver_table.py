"""The driver's ablation table from nothing (docs/evaluation.md, "Does the corpus teach a driver to drive?"): the
sensor-only rule floors, the controller's ceiling (privileged), the expert, and drivers trained on recovery data
with the levers against the copycat problem, all on one benchmark and seeds, in closed loop.

    python benchmarks/driver_table.py --routes 400 --bench long --seeds 3 --out /tmp/pd-driver-table
    python benchmarks/driver_table.py --variants "" --dagger 1 --dagger-variant cpu-hidden --planner ...  # this wave's

Stages: collect (pd-collect --perturb --start-offset: recovery data), describe, train the driver variants side by
side (one core each: `cpu` the CPU recipe, `cpu-hidden` the same with the last control hidden), optionally the
object-level planner (--planner: pd-train planner on the same corpus, the learning ceiling) and the DAgger loop
(--dagger N: pd-dagger's base driver with --dagger-variant's settings, then N iterations), then pd-eval on every
agent and pd-eval table. As benchmarks/eval_table.py (whose stage runner this uses), a stage that ended is skipped
when asked for with the same commands, so the same command resumes.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from eval_table import stage  # noqa: E402

VARIANTS = {
    "cpu": [],
    "cpu-hidden": ["--encoder.last_control_input", "false"],
    "cpu-unweighted": ["--train.keyframe_weight", "1"],
    # cpu-hidden, and taught to see what the expert reacts to (the affordance head on the facts' labels)
    "cpu-see": ["--encoder.last_control_input", "false", "--encoder.affordance_head", "true"],
    # cpu-see, and the rows where the expert reacts to a light, a sign, a yield or a lead weighted 3x
    "cpu-react": ["--encoder.last_control_input", "false", "--encoder.affordance_head", "true",
                  "--train.reacting_weight", "3"],
    # cpu-see, and a target-speed head that reads neither the speed nor the last control, with the time stood
    "cpu-speed": ["--encoder.last_control_input", "false", "--encoder.affordance_head", "true",
                  "--encoder.target_speed_head", "true"],
    # cpu-speed without the time stood
    "cpu-speed-blind": ["--encoder.last_control_input", "false", "--encoder.affordance_head", "true",
                        "--encoder.target_speed_head", "true", "--encoder.stood_input", "false"],
    # cpu-speed-blind, its affordance flags learnt harder: 4x weight on the loss, a set flag counted 4x
    "cpu-speed-blind-aff": ["--encoder.last_control_input", "false", "--encoder.affordance_head", "true",
                            "--encoder.target_speed_head", "true", "--encoder.stood_input", "false",
                            "--train.affordance_weight", "2.0", "--train.affordance_positive_weight", "4.0"],
}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=400)
    p.add_argument("--perturb", type=float, default=0.2, help="pd-collect --perturb (0: no recovery data)")
    p.add_argument("--start-offset", type=float, default=1.0, help="pd-collect --start-offset [m]")
    p.add_argument("--preset", default="cpu", help="pd-train preset of every driver variant")
    p.add_argument("--steps", type=int, default=None, help="the drivers' steps (default: the preset's)")
    p.add_argument("--variants", default="cpu,cpu-hidden", help=f"driver variants, of {', '.join(VARIANTS)}")
    p.add_argument("--dagger", type=int, default=0, help="pd-dagger iterations after its base driver (0: none)")
    p.add_argument("--dagger-variant", default="cpu", help="the settings of pd-dagger's drivers, of the --variants")
    p.add_argument("--dagger-bench", default="short", help="the benchmark pd-dagger drives to mine")
    p.add_argument("--planner", action="store_true", help="also train and evaluate the object-level planner")
    p.add_argument("--planner-steps", type=int, default=4000)
    p.add_argument("--agents", default="expert,rule,rule+lights,rule+signs,expert-waypoints",
                   help="the agents besides the drivers")
    p.add_argument("--bench", default="long")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("/tmp/pd-driver-table"))
    args = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    bin_dir = Path(sys.executable).parent
    o, w, times = args.out, str(args.workers), {}
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in [*variants, args.dagger_variant] if v not in VARIANTS]
    if unknown:
        sys.exit(f"driver_table: --variants {','.join(unknown)}: expected some of {', '.join(VARIANTS)}")

    def tool(name: str) -> str:
        return str(bin_dir / name)

    steps = [] if args.steps is None else ["--steps", str(args.steps)]
    stage("collect", [[tool("pd-collect"), "--routes", str(args.routes), "--out", str(o / "run"), "--workers", w,
                       "--seed", "0", "--perturb", str(args.perturb), "--start-offset", str(args.start_offset),
                       "--quiet"]], o, times)
    stage("describe", [[tool("pd-describe"), str(o / "run"), "--out", str(o / "corpus"), "--workers", w,
                        "--quiet"]], o, times)
    if variants:
        stage("train " + "+".join(variants),
              [[tool("pd-train"), "driver", "--data", str(o / "corpus"), "--out", str(o / f"ckpt-{v}"), "--preset",
                args.preset, *steps, "--workers", "0", *VARIANTS[v], "--quiet"] for v in variants], o, times)
    if args.planner:
        stage("train planner", [[tool("pd-train"), "planner", "--data", str(o / "corpus"), "--out",
                                 str(o / "ckpt-planner"), "--steps", str(args.planner_steps), "--quiet"]], o, times)
    common = ["--bench", args.bench, "--seeds", str(args.seeds), "--workers", w, "--quiet"]
    evals = {a: ["--agent", a] + (["--sensors", "none"] if a in ("expert", "expert-waypoints") else [])
             for a in args.agents.split(",") if a}
    if args.planner:
        evals["planner"] = ["--agent", "planner", "--ckpt", str(o / "ckpt-planner"), "--sensors", "none"]
    evals.update({f"driver-{v}": ["--agent", "driver", "--ckpt", str(o / f"ckpt-{v}")] for v in variants})
    for name, flags in evals.items():
        stage(f"eval {name}", [[tool("pd-eval"), "run", *flags, "--out", str(o / f"eval-{name}"), *common]],
              o, times)
    if args.dagger:
        stage("dagger", [[tool("pd-dagger"), "--run", str(o / "run"), "--out", str(o / "dagger"), "--iterations",
                          str(args.dagger), "--bench", args.dagger_bench, "--preset", args.preset, *steps,
                          "--train-args", " ".join(VARIANTS[args.dagger_variant]), "--eval-bench", args.bench,
                          "--eval-seeds", str(args.seeds), "--workers", w, "--quiet"]], o, times)
    tables = [str(o / f"eval-{n}") for n in evals] + [str(o / "dagger" / f"eval-{i}")
                                                        for i in range(0 if args.dagger else 1, args.dagger + 1)]
    subprocess.run([tool("pd-eval"), "table", *tables, "--csv", str(o / "table.csv"), "--plots", str(o / "plots")],
                   check=True)
    print("minutes per stage: " + ", ".join(f"{k} {v / 60:.1f}" for k, v in times.items()))


if __name__ == "__main__":
    main()
