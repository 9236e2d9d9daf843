"""The evaluation table from nothing: collect a corpus, describe it, train the tiny driver and the tiny LM on it (side
by side, one core each), then evaluate the expert, the driver and the LM closed-loop on one benchmark and seeds;
prints the table and how long each stage took.

    python benchmarks/eval_table.py --routes 200 --bench long --seeds 3 --out /tmp/pd-eval-table

Every stage that ended is skipped when it is asked for with the same commands, so the same command resumes after a
kill (each tool resumes its own stage); a stage asked for with other flags than it ran with stops the script.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def stage(name: str, commands: list[list[str]], out: Path, times: dict) -> None:
    """Runs `commands` side by side unless this stage already ended with the same commands (its marker in
    `out`/stages/ holds them), then writes the marker; records the stage's wall time. A marker of other commands
    stops the script: the folder holds a stage made with other flags. (Outputs are no markers: a checkpoint's
    `latest` exists from its first saved step, a run's summary.json after a stopped collection.)"""
    marker = out / "stages" / f"{name.replace(' ', '-').replace('+', 'and')}.json"
    wanted = json.dumps([[Path(argv[0]).name, *argv[1:]] for argv in commands], indent=1)  # not the venv's path
    if marker.exists():
        if marker.read_text() == wanted:
            print(f"== {name}: done ({marker})", flush=True)
            return
        sys.exit(f"eval_table: --out {out}: stage {name} was run with other commands ({marker}); use another --out")
    started = time.perf_counter()
    for argv in commands:
        print(f"$ {' '.join(argv)}", flush=True)
    procs = [subprocess.Popen(argv) for argv in commands]
    failed = [p.args for p in procs if p.wait() != 0]
    if failed:
        sys.exit(f"eval_table: stage {name} failed: {' '.join(failed[0])}")
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(wanted)
    times[name] = time.perf_counter() - started
    print(f"== {name}: {times[name]:.0f} s", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--routes", type=int, default=200)
    p.add_argument("--preset", default="quick", help="pd-train preset of the driver and the LM")
    p.add_argument("--driver-steps", type=int, default=None, help="default: the preset's")
    p.add_argument("--lm-steps", type=int, default=None, help="default: the preset's")
    p.add_argument("--bench", default="long")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--lm-hz", type=float, default=2.0, help="the LM's agent rate (one greedy answer is ~0.2 s on CPU)")
    p.add_argument("--out", type=Path, default=Path("/tmp/pd-eval-table"))
    args = p.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    bin_dir = Path(sys.executable).parent
    o, w, times = args.out, str(args.workers), {}

    def tool(name: str) -> str:
        return str(bin_dir / name)

    def steps(n: int | None) -> list[str]:
        return [] if n is None else ["--steps", str(n)]

    stage("collect", [[tool("pd-collect"), "--routes", str(args.routes), "--out", str(o / "run"), "--workers", w,
                       "--seed", "0", "--quiet"]], o, times)
    stage("describe", [[tool("pd-describe"), str(o / "run"), "--out", str(o / "corpus"), "--workers", w,
                        "--quiet"]], o, times)
    stage("train driver + lm",
          [[tool("pd-train"), "driver", "--data", str(o / "corpus"), "--out", str(o / "ckpt-driver"),
            "--preset", args.preset, *steps(args.driver_steps), "--quiet"],
           [tool("pd-train"), "lm", "--data", str(o / "corpus"), "--out", str(o / "ckpt-lm"),
            "--preset", args.preset, *steps(args.lm_steps), "--quiet"]],
          o, times)
    common = ["--bench", args.bench, "--seeds", str(args.seeds), "--workers", w, "--quiet"]
    evals = {"expert": ["--agent", "expert", "--sensors", "none"],
             "driver": ["--agent", "driver", "--ckpt", str(o / "ckpt-driver")],
             "lm": ["--agent", "lm", "--ckpt", str(o / "ckpt-lm"), "--agent-hz", str(args.lm_hz)]}
    for name, flags in evals.items():
        # pd-eval resumes a killed run itself; the marker says it finished.
        stage(f"eval {name}", [[tool("pd-eval"), "run", *flags, "--out", str(o / f"eval-{name}"), *common]],
              o, times)
    subprocess.run([tool("pd-eval"), "table", *(str(o / f"eval-{n}") for n in evals), "--csv",
                    str(o / "table.csv"), "--plots", str(o / "plots")], check=True)
    print("minutes per stage: " + ", ".join(f"{k} {v / 60:.1f}" for k, v in times.items()))


if __name__ == "__main__":
    main()
