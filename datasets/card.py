"""The dataset card's statistics and plots, counted from a corpus's own shards once they are written, and the plan
of what a Hugging Face upload of the corpus sends.

pd-describe calls `write_card` on the assembled corpus: it reads the shards row group by row group, the columns in
STAT_COLUMNS only (never the sensor bytes), so memory stays flat whatever the corpus's size; draws the plots into
`card/` with matplotlib's Agg canvas where matplotlib is installed (the `train` extra), and says so in the card where
it is not; then writes README.md. Card and plots are byte-identical across rebuilds of the same corpus.

    python -m promptdrive.datasets.card --upload-plan CORPUS [--repo-id USER/NAME]

prints the files an upload sends and the `huggingface_hub` call that sends exactly those (no network here).
"""

from __future__ import annotations

import argparse
import io
import math
import re
import sys
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from promptdrive.common.outputs import write_atomic
from promptdrive.common.errors import PromptDriveError
from promptdrive.datasets.format import (
    CARD_FILE, INFO_FILE, SPLITS, TASKS, CorpusInfo, card_text, open_corpus, verify_shards,
)

# What the statistics read of a shard: never the sensor columns (nearly all of its bytes).
STAT_COLUMNS = ("town", "weather", "command", "task", "split", "route", "run", "speed", "steer", "throttle", "brake",
                "prev_brake", "x", "y")
GROUPS = ("town", "weather", "command", "task")  # rows per value of each, per split
PLOTS = {"speed": "card/speed.png", "controls": "card/controls.png", "route_map": "card/route_map.png"}
STOP_SPEED = 0.3  # [m/s] below it a frame counts as stopped (the text's "stopped" too)
HELD_BRAKE = 0.5  # a stopped frame whose last control braked harder than this is a held stop
SPEED_BIN = 0.5  # [m/s] the speed histogram's bin
CONTROL_RANGES = {"steer": (-1.0, 1.0), "throttle": (0.0, 1.0), "brake": (0.0, 1.0)}
CONTROL_BINS = 40
# The route map keeps one point per visited cell and split, not per frame: its memory is the towns' size.
MAP_CELL_M = 1.0
SPLIT_COLOURS = {"train": "tab:blue", "validation": "tab:orange", "test": "tab:green"}
UPLOAD_PATTERNS = (CARD_FILE, INFO_FILE, "data/*.parquet", "card/*.png")  # the generic form of an upload plan


@dataclass
class CardStats:
    """Counts of a corpus's rows (every row) and frames (task-1 rows: a frame has exactly one, and its task-2/3 rows
    repeat its numbers), per split."""

    rows: Counter = field(default_factory=Counter)
    frames: Counter = field(default_factory=Counter)
    routes: dict = field(default_factory=lambda: defaultdict(set))  # split -> {(run, town, route)}
    braking: Counter = field(default_factory=Counter)  # frames with brake > 0
    stopped: Counter = field(default_factory=Counter)  # frames with speed < STOP_SPEED
    held: Counter = field(default_factory=Counter)  # stopped frames with prev_brake > HELD_BRAKE
    drive_offs: Counter = field(default_factory=Counter)  # held stops whose label has throttle > 0
    speed_sum: Counter = field(default_factory=Counter)  # [m/s] summed in shard order (the same in every rebuild)
    groups: dict = field(default_factory=lambda: {g: Counter() for g in GROUPS})  # column -> {(value, split): rows}
    speed_hist: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # frames per SPEED_BIN from 0
    control_hist: dict = field(default_factory=lambda: {c: np.zeros(CONTROL_BINS, np.int64) for c in CONTROL_RANGES})
    cells: dict = field(default_factory=lambda: defaultdict(set))  # town -> {(split index, cell x, cell y)}

    def add(self, t) -> None:
        """One row group (a table of STAT_COLUMNS)."""
        col = {c: t.column(c).to_pylist() for c in ("town", "weather", "command", "task", "split", "route", "run")}
        split = col["split"]
        self.rows.update(split)
        for g in GROUPS:
            self.groups[g].update(zip(col[g], split))
        for run, town, route, s in zip(col["run"], col["town"], col["route"], split):
            self.routes[s].add((run, town, route))
        drive = np.asarray(col["task"]) == 1
        num = {c: t.column(c).to_numpy(zero_copy_only=False)[drive]
               for c in ("speed", "steer", "throttle", "brake", "prev_brake", "x", "y")}
        frame_split = np.asarray(split, dtype=object)[drive]
        for s in sorted(set(frame_split)):
            m = frame_split == s
            self.frames[s] += int(m.sum())
            self.braking[s] += int((num["brake"][m] > 0).sum())
            stopped = m & (num["speed"] < STOP_SPEED)
            held = stopped & (num["prev_brake"] > HELD_BRAKE)
            self.stopped[s] += int(stopped.sum())
            self.held[s] += int(held.sum())
            self.drive_offs[s] += int((held & (num["throttle"] > 0)).sum())
            self.speed_sum[s] += float(num["speed"][m].astype(np.float64).sum())
        speed = num["speed"][np.isfinite(num["speed"])]
        bins = np.bincount(np.floor(np.maximum(speed, 0.0) / SPEED_BIN).astype(np.int64))
        if len(bins) > len(self.speed_hist):
            self.speed_hist = np.pad(self.speed_hist, (0, len(bins) - len(self.speed_hist)))
        self.speed_hist[: len(bins)] += bins
        for c, (lo, hi) in CONTROL_RANGES.items():
            # Clipped into the range first: np.histogram drops what lies outside, and every frame is counted.
            self.control_hist[c] += np.histogram(np.clip(num[c], lo, hi), CONTROL_BINS, (lo, hi))[0]
        towns = np.asarray(col["town"], dtype=object)[drive]
        ok = np.isfinite(num["x"]) & np.isfinite(num["y"])
        cx = np.floor(num["x"] / MAP_CELL_M).astype(np.int64)
        cy = np.floor(num["y"] / MAP_CELL_M).astype(np.int64)
        for town, s, x, y, good in zip(towns, frame_split, cx.tolist(), cy.tolist(), ok):
            if good:
                self.cells[town].add((SPLITS.index(s), x, y))


def count(root: str | Path, info: CorpusInfo) -> CardStats:
    """The statistics of the shards info.json lists, streamed row group by row group."""
    stats = CardStats()
    for shard in info.shards:
        shard_file = pq.ParquetFile(Path(root) / shard["path"])
        for g in range(shard_file.num_row_groups):
            stats.add(shard_file.read_row_group(g, columns=list(STAT_COLUMNS)))
    return stats


def _share(n: int, of: int) -> str:
    return f"{n / of:.3f}" if of else "—"


def statistics_text(stats: CardStats, plots: dict | None) -> list[str]:
    """The card's Statistics section. `plots`: name -> path of those drawn; None: matplotlib is not installed."""
    splits = [s for s in SPLITS if stats.rows.get(s)]
    head = " | ".join(splits + ["all"])
    rule = "|---" * (len(splits) + 2) + "|"

    def row(label: str, per_split: list[str], total: str) -> str:
        return f"| {label} | " + " | ".join(per_split + [total]) + " |"

    frames = sum(stats.frames.values())
    all_routes = set().union(*stats.routes.values()) if stats.routes else set()
    lines = ["## Statistics", "",
             "Counted from the shards. A frame has one task-1 row (tasks 2 and 3 add rows of the same frame): the "
             "frame statistics count task-1 rows. Brake share: frames with brake > 0; stop share: frames with speed "
             f"< {STOP_SPEED:g} m/s; held stops: stopped frames whose last control (`prev_brake`, which the shipped "
             f"prompts give) braked harder than {HELD_BRAKE:g}, and the share of them whose label drives off "
             "(throttle > 0). "
             "That share is small (a stop lasts many frames and ends in one), so a model that reads the last control "
             "can learn that a held stop goes on, and never drive off (the inertia problem of behaviour cloning, "
             "Codevilla et al. 2019): weigh or resample those frames, or hide the last control, if that is seen.", "",
             f"| | {head} |", rule,
             row("rows", [str(stats.rows[s]) for s in splits], str(sum(stats.rows.values()))),
             row("frames", [str(stats.frames[s]) for s in splits], str(frames)),
             row("routes", [str(len(stats.routes[s])) for s in splits], str(len(all_routes))),
             row("brake share", [_share(stats.braking[s], stats.frames[s]) for s in splits],
                 _share(sum(stats.braking.values()), frames)),
             row("stop share", [_share(stats.stopped[s], stats.frames[s]) for s in splits],
                 _share(sum(stats.stopped.values()), frames)),
             row("held stops", [_share(stats.held[s], stats.frames[s]) for s in splits],
                 _share(sum(stats.held.values()), frames)),
             row("drive-offs of held stops", [_share(stats.drive_offs[s], stats.held[s]) for s in splits],
                 _share(sum(stats.drive_offs.values()), sum(stats.held.values()))),
             row("mean speed [m/s]", [f"{stats.speed_sum[s] / stats.frames[s]:.2f}" if stats.frames[s] else "—"
                                      for s in splits],
                 f"{sum(stats.speed_sum.values()) / frames:.2f}" if frames else "—")]
    for g in GROUPS:
        counts = stats.groups[g]
        values = sorted({v for v, _ in counts}, key=lambda v: (v is None, v))
        lines += ["", f"Rows per {g}:", "", f"| {g} | {head} |", rule]
        for v in values:
            label = f"{v} ({TASKS.get(v, '?')})" if g == "task" else ("(null)" if v is None else str(v))
            lines.append(row(label, [str(counts[(v, s)]) for s in splits], str(sum(counts[(v, s)] for s in SPLITS))))
    lines.append("")
    if plots is None:
        lines.append("Plots: not drawn (matplotlib is not installed where the corpus was built: "
                     "`pip install 'promptdrive[train]'` and rebuild).")
    elif not plots:
        lines.append("Plots: none (no frames).")
    else:
        captions = {"speed": "Speed of the frames", "controls": "The expert's controls (the label) of the frames",
                    "route_map": "The frames' positions per town, in its world frame (m), by split"}
        lines += [f"![{captions[name]}]({path})" for name, path in plots.items()]
    return lines


def draw_plots(stats: CardStats, root: str | Path) -> dict | None:
    """The speed and control histograms and the route map as PNGs under `root`/card; name -> path of those drawn,
    None without matplotlib. Deterministic: the Agg canvas, matplotlib's default style and no Software metadata."""
    try:
        import matplotlib.style
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return None
    if not sum(stats.frames.values()):
        return {}
    root = Path(root)
    (root / "card").mkdir(exist_ok=True)

    def save(fig, name: str) -> None:
        buf = io.BytesIO()
        fig.savefig(buf, format="png", metadata={"Software": None})  # matplotlib would stamp its version
        (root / PLOTS[name]).write_bytes(buf.getvalue())

    with matplotlib.style.context("default"):  # not the user's matplotlibrc: the same bytes everywhere
        fig = Figure(figsize=(6, 3), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        edges = np.arange(len(stats.speed_hist) + 1) * SPEED_BIN
        ax.stairs(stats.speed_hist, edges, fill=True)
        ax.axvline(STOP_SPEED, color="k", linestyle="--", linewidth=0.8, label=f"stopped: < {STOP_SPEED:g} m/s")
        ax.set(xlabel="speed [m/s]", ylabel="frames", title=f"Speed ({SPEED_BIN:g} m/s bins)")
        ax.legend()
        save(fig, "speed")

        fig = Figure(figsize=(9, 3), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        for i, (c, (lo, hi)) in enumerate(CONTROL_RANGES.items()):
            ax = fig.add_subplot(1, 3, i + 1)
            counts = stats.control_hist[c]
            ax.stairs(counts, np.linspace(lo, hi, CONTROL_BINS + 1), fill=True)
            if counts.any():
                ax.set_yscale("log")  # most frames hold one value (no brake, steady steer): the rest would vanish
            ax.set(xlabel=c + (" (+ = left)" if c == "steer" else ""), ylabel="frames" if i == 0 else None)
        fig.suptitle("The expert's controls (the label)")
        save(fig, "controls")

        towns = sorted(stats.cells)
        cols = min(len(towns), 3)
        rows = math.ceil(len(towns) / cols)
        fig = Figure(figsize=(4 * cols, 4 * rows), dpi=100, layout="constrained")
        FigureCanvasAgg(fig)
        for i, town in enumerate(towns):
            ax = fig.add_subplot(rows, cols, i + 1)
            cells = sorted(stats.cells[town])  # a set's order is not the same in every process
            for si, split in enumerate(SPLITS):
                pts = np.array([(x, y) for s, x, y in cells if s == si], dtype=np.float64).reshape(-1, 2)
                if len(pts):
                    ax.plot((pts[:, 0] + 0.5) * MAP_CELL_M, (pts[:, 1] + 0.5) * MAP_CELL_M, ".", markersize=2,
                            color=SPLIT_COLOURS[split], label=split)
            ax.set_aspect("equal", adjustable="datalim")
            ax.set(title=town, xlabel="x [m] (east)", ylabel="y [m] (north)")
            ax.legend(markerscale=4, fontsize="small")
        fig.suptitle("Frames per town, in its world frame")
        save(fig, "route_map")
    return dict(PLOTS)


def write_card(root: str | Path, info: CorpusInfo, name: str) -> None:
    """The card of the corpus assembled in `root` (its shards written and listed in `info`): statistics counted from
    the shards, the plots under card/, then README.md."""
    stats = count(root, info)
    plots = draw_plots(stats, root)
    write_atomic(Path(root) / CARD_FILE, card_text(info, name, statistics_text(stats, plots)))


def corpus_owns(name: str) -> bool:
    """Whether a file at `name` (relative to a corpus) is one pd-describe writes: info.json, the card, its plots or
    a shard (by SHARD_PATH's pattern, whatever its index). Anything else in a corpus folder is the user's, which a
    rebuild in place keeps (common.outputs.keep_foreign_files)."""
    if name in (INFO_FILE, CARD_FILE) or (name.startswith("card/") and name.endswith(".png")):
        return True
    return re.fullmatch(rf"data/({'|'.join(SPLITS)})-\d{{5}}\.parquet", name) is not None  # SHARD_PATH's names


def upload_plan(corpus: str | Path) -> list[tuple[str, int]]:
    """What an upload of the corpus sends: (path in the corpus, bytes) of the card, info.json, the shards info.json
    lists (checked there at their size) and the plots, in that order; nothing else (no temporary or stray file)."""
    root = Path(corpus)
    info = open_corpus(root)
    verify_shards(root, info, hashes=False)
    if not (root / CARD_FILE).is_file():
        raise PromptDriveError(f"{root / CARD_FILE}: no dataset card (rebuild the corpus with pd-describe)")
    paths = [CARD_FILE, INFO_FILE, *(s["path"] for s in info.shards),
             *(p for p in PLOTS.values() if (root / p).is_file())]
    return [(p, (root / p).stat().st_size) for p in paths]


def upload_command(corpus: str | Path, repo_id: str = "USER/NAME") -> str:
    """The huggingface_hub call that uploads exactly the plan: its files as allow_patterns (exact paths match only
    themselves)."""
    patterns = ", ".join(repr(p) for p, _ in upload_plan(corpus))
    return ("from huggingface_hub import HfApi\n"
            f"HfApi().upload_folder(folder_path={str(corpus)!r}, repo_id={repo_id!r}, repo_type='dataset',\n"
            f"                      allow_patterns=[{patterns}])")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m promptdrive.datasets.card", description=__doc__.split("\n\n")[0])
    parser.add_argument("--upload-plan", metavar="CORPUS", required=True,
                        help="print the files an upload of CORPUS sends and the huggingface_hub call that sends them")
    parser.add_argument("--repo-id", default="USER/NAME", help="the dataset repository to name in the call")
    args = parser.parse_args(argv)
    try:
        plan = upload_plan(args.upload_plan)
        command = upload_command(args.upload_plan, args.repo_id)
    except PromptDriveError as e:
        print(f"card: error: {e}", file=sys.stderr)
        return 2
    for path, size in plan:
        print(f"{size:>12}  {path}")
    print(f"{sum(size for _, size in plan):>12}  in {len(plan)} files\n\n{command}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
