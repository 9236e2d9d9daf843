"""pd-export: a corpus in the formats other trainers read as they are (docs/exports.md).

    pd-export chat corpora/demo exports/demo-chat        # TRL's conversational vision format (Parquet + JSONL)
    pd-export llava corpora/demo exports/demo-llava      # LLaVA conversation JSON, the camera as JPEG files
    pd-export lerobot corpora/demo exports/demo-lerobot  # a LeRobot v3.0 dataset, one episode per route
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from promptdrive.common.errors import (
    BadValue, PromptDriveError, full_disk_status, interrupted_status, stop_on_sigterm,
)

from .export import KINDS, LEROBOT_DATA_FILE_MB, export

HELP = {"chat": "TRL's conversational vision format: messages + images, Parquet per split (and JSONL without images)",
        "llava": "LLaVA / ShareGPT conversation JSON per split, the camera as JPEG files beside it",
        "lerobot": "a LeRobot v3.0 dataset: one episode per route, state, action and the camera per frame"}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="pd-export", description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n", 1)[1])
    kinds = p.add_subparsers(dest="kind", required=True, metavar="{" + ",".join(KINDS) + "}")
    for kind in KINDS:
        k = kinds.add_parser(kind, help=HELP[kind], description=HELP[kind],
                             formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        k.add_argument("corpus", type=Path, metavar="CORPUS", help="a corpus folder (pd-describe --out)")
        k.add_argument("out", type=Path, metavar="OUT", help="the export's folder: new, empty or an export of the "
                       "same kind (replaced whole once the new one is complete)")
        if kind == "lerobot":
            k.add_argument("--file-mb", type=int, default=LEROBOT_DATA_FILE_MB,
                           help="a data file is closed after the episode that takes it past this size")
        k.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    stop_on_sigterm()
    try:
        options = {}
        if args.kind == "lerobot":
            if args.file_mb < 1:
                raise BadValue(f"--file-mb must be at least 1, got {args.file_mb}")
            options["data_file_bytes"] = args.file_mb * 2**20
        meta = export(args.kind, args.corpus, args.out, quiet=args.quiet, **options)
    except PromptDriveError as e:
        print(f"pd-export: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        return full_disk_status("pd-export", e)
    except KeyboardInterrupt as e:
        print(f"\npd-export: interrupted; {args.out} is as it was", file=sys.stderr)
        return interrupted_status(e)
    counts = ", ".join(f"{k} {v}" for k, v in meta["counts"].items())
    print(f"{args.kind} export:  {args.out}  ({counts})")
    print(f"from:  {meta['corpus']['path']}  (corpus format {meta['corpus']['version']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
