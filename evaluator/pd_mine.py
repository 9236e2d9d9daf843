"""pd-mine: the base driving model's error data over a corpus split, or closed-loop (docs/mining.md).

    pd-mine --data corpora/x --ckpt ckpt/driver --out mined/x                 # the train split
    pd-mine --data corpora/x --ckpt ckpt/driver --out mined/x-val --split validation
    pd-mine --closed-loop --bench short --ckpt ckpt/driver --out mined/dagger --beta 0.5   # DAgger, in the simulator
    pd-describe mined/dagger/eval --out corpora/dagger --tasks 1,2,3 --errors mined/dagger  # ... its corpus
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from promptdrive.common.errors import (
    BadValue, PromptDriveError, full_disk_status, interrupted_status, stop_on_sigterm,
)
from promptdrive.common.memory import keep_freed_memory
from promptdrive.common.storage import location
from promptdrive.trainer.devices import check_device

SPLITS = ("train", "validation", "test")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pd-mine", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--data", type=location, default=None, help="a pd-describe corpus (offline mining): a folder, or "
                   "s3://bucket/prefix")
    p.add_argument("--ckpt", required=True, help="the base driver: a pd-train driver --out folder")
    p.add_argument("--out", type=Path, required=True, help="the mined folder (mined.parquet, mined.json)")
    p.add_argument("--split", default="train", help=f"the corpus split to mine: {' | '.join(SPLITS)}")
    p.add_argument("--batch-size", type=int, default=32, help="frames per forward pass")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--closed-loop", action="store_true", help="DAgger: the driver drives --bench routes, the expert "
                   "labels every frame and takes over at a share --beta of the driver's calls")
    p.add_argument("--bench", default="short", help="--closed-loop: the benchmark whose routes are driven")
    p.add_argument("--seeds", type=int, default=1, help="--closed-loop: traffic seeds per route")
    p.add_argument("--beta", type=float, default=0.5, help="--closed-loop: the share of agent calls the expert "
                   "drives instead (DAgger's mixing)")
    p.add_argument("--agent", default="driver", help="--closed-loop: the agent that drives, driver or driver+guard "
                   "(its safety layer over the same checkpoint)")
    p.add_argument("--agent-hz", type=float, default=10.0, help="--closed-loop: driver calls per simulated second")
    p.add_argument("--workers", type=int, default=1, help="--closed-loop: simulator processes")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()
    keep_freed_memory()  # torch's batch tensors: a third of a forward pass was page faults
    try:
        if args.split not in SPLITS:
            raise BadValue(f"--split {args.split!r}: expected one of {', '.join(SPLITS)}")
        if args.batch_size < 1:
            raise BadValue(f"--batch-size must be at least 1, got {args.batch_size}")
        check_device(args.device)
        from promptdrive.common.outputs import claim_output

        from .mine import MINED

        # Never into, onto or above what it reads: the checkpoint, and the corpus where one is given.
        claim_output(args.out, MINED, {"checkpoint (--ckpt)": args.ckpt,
                                       **({"corpus (--data)": args.data} if args.data is not None else {})})
        if args.closed_loop:
            from .benchmarks import BENCHMARKS
            from .dagger import mine_closed_loop

            if args.bench not in BENCHMARKS:
                raise BadValue(f"--bench {args.bench!r}: expected one of {', '.join(BENCHMARKS)}")
            if args.seeds < 1 or args.workers < 1:
                raise BadValue("--seeds and --workers must be at least 1")
            if not 0 < args.agent_hz <= 20:
                raise BadValue(f"--agent-hz must be in (0, 20] (the simulation's rate), got {args.agent_hz}")
            meta = mine_closed_loop(BENCHMARKS[args.bench], args.ckpt, args.out, list(range(args.seeds)), args.beta,
                                    args.workers, args.agent_hz, args.device, args.quiet, agent=args.agent)
            print(f"pd-mine: {meta['rows']} closed-loop frames of {args.bench} (beta {args.beta}), "
                  f"{meta['before_infraction']} just before an infraction -> {args.out}; describe them with "
                  f"pd-describe {meta['eval']} --tasks 1,2,3 --errors {args.out}")
            return 0
        if args.data is None:
            raise BadValue("--data CORPUS is needed (or --closed-loop)")
        from .mine import driver_predictor, mine

        predict, source, lidar_input = driver_predictor(args.ckpt, args.device)
        meta = mine(args.data, args.out, predict, args.split, args.batch_size, lidar_input, source, args.quiet)
    except PromptDriveError as e:
        print(f"pd-mine: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        return full_disk_status("pd-mine", e)
    except KeyboardInterrupt as e:
        print(f"pd-mine: interrupted; the parts mined so far are kept in {args.out}/parts, and the same command "
              "resumes from them", file=sys.stderr)
        return interrupted_status(e)
    print(f"pd-mine: {meta['rows']} frames of {args.data} ({args.split}) at {meta['frames_per_second']} frames/s "
          f"-> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
