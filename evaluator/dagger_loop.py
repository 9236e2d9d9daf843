"""pd-dagger: DAgger as one command (docs/mining.md, "The DAgger loop"): train the driver on a run's corpus, then N
times drive the mining benchmark with it in closed loop (the expert labels every frame and takes over a share β of
the calls, β decaying by --beta-decay each iteration), add those logs to the corpus and fine-tune the last driver on
the aggregate; every driver is evaluated on --eval-bench, and the table and plot give DS per iteration.

    pd-dagger --run runs/c400 --out dagger/c400 --iterations 2 --bench short --eval-bench long

    <out>/corpus-0, driver-0, eval-0          the base driver: the run's corpus, its training, its evaluation
    <out>/mined-I/daggerI/logs/*.mcap          iteration I's closed-loop logs (the expert's labels), I = 1..N
    <out>/aggregate-I/routes/                  the run's logs and every iteration's so far (links), described into
    <out>/corpus-I, driver-I, eval-I           ... the aggregate corpus, the fine-tuned driver, its evaluation
    <out>/loop.json                            the settings and each stage once it ended
    <out>/dagger.md, dagger.png                DS / RC / IS per iteration

The same command resumes: a stage that ended is skipped, one that was cut resumes where its command does
(pd-describe, pd-train and pd-eval all resume). Another command in the same --out is refused.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from promptdrive.common.errors import BadValue, PromptDriveError, interrupted_status, stop_on_sigterm
from promptdrive.common.memory import keep_freed_memory
from promptdrive.common.outputs import OutputKind, claim_output, read_json_object, write_json_atomic

LOOP_FILE = "loop.json"
DAGGER_LOOP = OutputKind("DAgger loop", f"one holds the {LOOP_FILE} of pd-dagger",
                         lambda folder: read_json_object(folder / LOOP_FILE) is not None)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pd-dagger", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--run", type=Path, required=True, help="a pd-collect run: the expert's logs")
    p.add_argument("--out", type=Path, required=True, help="the loop's folder (layout in the module's doc)")
    p.add_argument("--iterations", type=int, default=2, help="DAgger iterations after the base driver")
    p.add_argument("--bench", default="short", help="the benchmark whose routes are driven to mine (NAME:K: its "
                   "first K routes)")
    p.add_argument("--seeds", type=int, default=1, help="traffic seeds per mining route")
    p.add_argument("--beta", type=float, default=0.5, help="iteration 1's share of calls the expert drives")
    p.add_argument("--beta-decay", type=float, default=0.5, help="β of iteration I is beta × decay^(I-1)")
    p.add_argument("--eval-bench", default="long", help="the benchmark every driver is evaluated on (NAME:K: its "
                   "first K routes)")
    p.add_argument("--eval-seeds", type=int, default=1, help="evaluation seeds")
    p.add_argument("--agent", default="driver", help="the agent every iteration mines and is evaluated with: driver "
                   "or driver+guard (its safety layer over the same checkpoint)")
    p.add_argument("--agent-hz", type=float, default=10.0, help="driver calls per simulated second")
    p.add_argument("--workers", type=int, default=2, help="simulator and describing processes")
    p.add_argument("--preset", default="quick", help="pd-train preset")
    p.add_argument("--steps", type=int, default=None, help="the base driver's steps (default: the preset's)")
    p.add_argument("--iteration-steps", type=int, default=None, help="fine-tuning steps per iteration (default: "
                   "half the base driver's)")
    p.add_argument("--train-args", default="", help="more pd-train flags for every driver, e.g. "
                   "'--train.keyframe_weight 4'")
    p.add_argument("--describe-args", default="", help="more pd-describe flags for every corpus")
    p.add_argument("--quiet", action="store_true", help="no progress")
    return p


class Loop:
    """The loop's stages in order, each skipped when loop.json says it ended with the same settings."""

    def __init__(self, args: argparse.Namespace):
        from promptdrive.trainer.presets import PRESETS

        from .benchmarks import benchmark

        self.bench, self.eval_bench = benchmark(args.bench), benchmark(args.eval_bench, "--eval-bench")
        if args.preset not in PRESETS:
            raise BadValue(f"--preset {args.preset!r}: expected one of {', '.join(PRESETS)}")
        if args.iterations < 0 or args.seeds < 1 or args.eval_seeds < 1 or args.workers < 1:
            raise BadValue("--iterations must be at least 0, --seeds, --eval-seeds and --workers at least 1")
        if not 0.0 <= args.beta < 1.0 or not 0.0 <= args.beta_decay <= 1.0:
            raise BadValue(f"--beta {args.beta} must be in [0, 1) and --beta-decay {args.beta_decay} in [0, 1]")
        from .dagger import DAGGER_AGENTS

        if args.agent not in DAGGER_AGENTS:
            raise BadValue(f"--agent {args.agent!r}: expected one of {', '.join(DAGGER_AGENTS)}")
        if not (args.run / "routes").is_dir():
            raise BadValue(f"--run {args.run}: not a pd-collect run (no routes/ folder)")
        self.args = args
        self.out = claim_output(args.out, DAGGER_LOOP, {"run (--run)": args.run})
        self.out.mkdir(parents=True, exist_ok=True)
        base_steps = args.steps or PRESETS[args.preset].train.steps
        self.steps = [base_steps] + [args.iteration_steps or max(1, base_steps // 2)] * args.iterations
        # (the default agent is left out: loops begun before the choice existed resume as they were)
        self.settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in sorted(vars(args).items())
                         if k not in ("quiet", "workers", "iterations") and (k, v) != ("agent", "driver")}
        state = read_json_object(self.out / LOOP_FILE) or {"settings": self.settings, "stages": {}}
        if state["settings"] != self.settings:
            changed = sorted(k for k in self.settings if state["settings"].get(k) != self.settings[k])
            raise BadValue(f"--out {args.out}: a loop of other settings ({', '.join(changed)}); use another --out")
        self.state = state
        write_json_atomic(self.out / LOOP_FILE, self.state)

    def stage(self, name: str, run, again: bool = False) -> None:
        """Runs `run()` unless stage `name` ended before; records its wall time once it has. `again`: run it every
        time (an evaluation resumes in no time, and drives again the routes the simulation crashed on)."""
        done = self.state["stages"].get(name)
        if done is not None and not again:
            self.say(f"{name}: done")
            return
        self.say(f"{name} ...")
        started = time.perf_counter()
        status = run()
        if status in (130, 143):  # the stage's command was interrupted: so is the loop
            raise KeyboardInterrupt
        if status not in (None, 0):
            raise PromptDriveError(f"stage {name} failed (exit status {status}); the same command resumes it")
        if done is not None:
            return
        self.state["stages"][name] = {"wall_s": round(time.perf_counter() - started, 1)}
        write_json_atomic(self.out / LOOP_FILE, self.state)

    def say(self, text: str) -> None:
        if not self.args.quiet:
            print(f"pd-dagger: {text}", file=sys.stderr, flush=True)

    def run(self) -> list[dict]:
        from promptdrive.descriptor.pd_describe import main as describe
        from promptdrive.trainer.pd_train import main as train

        from .agents import AgentSpec
        from .dagger import mine_closed_loop
        from .run import evaluate

        a, out = self.args, self.out
        quiet = ["--quiet"] if a.quiet else []
        for i, steps in enumerate(self.steps):
            source = a.run if i == 0 else out / f"aggregate-{i}"
            if i > 0:
                beta = a.beta * a.beta_decay ** (i - 1)
                self.stage(f"mine-{i}", lambda i=i, beta=beta: mine_closed_loop(
                    self.bench, str(out / f"driver-{i - 1}"), out / f"mined-{i}", list(range(a.seeds)), beta,
                    a.workers, a.agent_hz, quiet=a.quiet, eval_name=f"dagger{i}", agent=a.agent) and None,
                    again=True)
                self.stage(f"aggregate-{i}", lambda i=i: self.aggregate(i))
            self.stage(f"describe-{i}", lambda source=source, i=i: describe(
                [str(source), "--out", str(out / f"corpus-{i}"), "--workers", str(a.workers), *quiet,
                 *a.describe_args.split()]))
            init = ["--init-from", str(out / f"driver-{i - 1}")] if i > 0 else []
            self.stage(f"train-{i}", lambda i=i, steps=steps, init=init: train(
                ["driver", "--data", str(out / f"corpus-{i}"), "--out", str(out / f"driver-{i}"), "--preset",
                 a.preset, "--steps", str(steps), "--workers", "0", *init, *quiet, *a.train_args.split()]))
            self.stage(f"eval-{i}", lambda i=i: evaluate(
                self.eval_bench, AgentSpec(a.agent, str(out / f"driver-{i}")), list(range(a.eval_seeds)),
                out / f"eval-{i}", a.workers, agent_hz=a.agent_hz, quiet=a.quiet) and None, again=True)
        return self.report()

    def aggregate(self, i: int) -> None:
        """aggregate-I/routes/: links to the run's logs and to every iteration's closed-loop logs up to I."""
        from .run import LOGS_DIR

        routes = self.out / f"aggregate-{i}" / "routes"
        routes.mkdir(parents=True, exist_ok=True)
        sources = [(p.name, p) for p in sorted((self.args.run / "routes").glob("*.mcap"))]
        for j in range(1, i + 1):
            sources += [(f"dagger{j}-{p.name}", p)
                        for p in sorted((self.out / f"mined-{j}" / f"dagger{j}" / LOGS_DIR).glob("*.mcap"))]
        for name, path in sources:
            link = routes / name
            if not link.is_symlink():
                link.symlink_to(path.resolve())

    def report(self) -> list[dict]:
        """DS / RC / IS per iteration (the evaluations' global records), as dagger.md and dagger.png."""
        from .run import seed_std

        rows = []
        for i, steps in enumerate(self.steps):
            results = read_json_object(self.out / f"eval-{i}" / "results.json")
            if results is None:
                continue
            g = results["_checkpoint"]["global_record"]
            m, s = g["scores_mean"], seed_std(g)
            stages = self.state["stages"]
            minutes = sum(stages.get(f"{k}-{j}", {}).get("wall_s", 0.0) for j in range(i + 1)
                          for k in ("train",)) / 60
            rows.append({"iteration": i, "beta": None if i == 0 else self.args.beta * self.args.beta_decay ** (i - 1),
                         "steps": sum(self.steps[:i + 1]), "DS": m["score_composed"], "DS_std": s["score_composed"],
                         "RC": m["score_route"], "IS": m["score_penalty"], "train_min": round(minutes, 1)})
        lines = ["| iteration | β | steps | DS | RC | IS | training [min] |", "|---|---|---|---|---|---|---|"]
        lines += [f"| {r['iteration']} | {'—' if r['beta'] is None else round(r['beta'], 3)} | {r['steps']} | "
                  f"{r['DS']:.2f} ± {r['DS_std']:.2f} | {r['RC']:.2f} | {r['IS']:.3f} | {r['train_min']} |"
                  for r in rows]
        (self.out / "dagger.md").write_text(f"DAgger on {self.args.bench}, evaluated on {self.args.eval_bench}\n\n"
                                            + "\n".join(lines) + "\n")
        if rows:
            _plot(rows, self.out / "dagger.png", self.args.eval_bench)
        return rows


def _plot(rows: list[dict], png: Path, bench: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # the train extra brings it; without, the table alone
        return
    from promptdrive.common.outputs import atomic_path

    fig, ax = plt.subplots(figsize=(5, 3.2))
    it = [r["iteration"] for r in rows]
    ax.errorbar(it, [r["DS"] for r in rows], yerr=[r["DS_std"] for r in rows], marker="o", label="DS")
    ax.plot(it, [r["RC"] for r in rows], marker="s", linestyle="--", label="RC")
    ax.set_xlabel("DAgger iteration (0: the base driver)")
    ax.set_ylabel(f"{bench} score")
    ax.set_xticks(it)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    with atomic_path(png) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()
    keep_freed_memory()  # torch's batch tensors: a third of a forward pass was page faults
    try:
        rows = Loop(args).run()
    except PromptDriveError as e:
        print(f"pd-dagger: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        print(f"pd-dagger: interrupted; the stages that ended are in {args.out}/{LOOP_FILE}, and the same command "
              "resumes", file=sys.stderr)
        return interrupted_status(e)
    for r in rows:
        print(f"pd-dagger: iteration {r['iteration']}: DS {r['DS']:.2f} ± {r['DS_std']:.2f}, RC {r['RC']:.2f}, "
              f"IS {r['IS']:.3f} ({r['steps']} steps)")
    print(f"pd-dagger: table {args.out / 'dagger.md'}, plot {args.out / 'dagger.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
