"""Table I / II shaped summaries of evaluations: one row per evaluation (agent × benchmark), DS, RC and IS as
mean ± std over seeds, infractions per km and the success rate; Markdown to print, CSV to keep."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

from promptdrive.common.definitions import INFRACTIONS
from promptdrive.common.errors import PromptDriveError
from promptdrive.common.outputs import OutputKind, write_atomic

from .abilities import ABILITIES, ABILITY_LABELS
from .agents import PRIVILEGED
from .run import RESULTS_FILE, seed_std, verify_results

COLLISIONS = tuple(k.leaderboard for k in INFRACTIONS.values() if k.name.startswith("collision_"))
COLUMNS = ("method", "benchmark", "seeds", "DS", "RC", "IS", "collisions/km", "red lights/km", "off-road/km",
           "success %", "routes", "LM re-queries / corrections / calls", "latency p50 / p95 [ms]", "wall [min]")
PLOTTED_INFRACTIONS = {k.leaderboard: k.label for k in INFRACTIONS.values()}
_KIND_OF = {name: kind for kind, name in PLOTTED_INFRACTIONS.items()}


def load_results(evals: list[Path]) -> list[dict]:
    """The verified results.json of each pd-eval run --out folder."""
    out = []
    for folder in evals:
        path = Path(folder) / RESULTS_FILE
        if not path.is_file():
            raise PromptDriveError(f"{folder}: no {RESULTS_FILE} (a pd-eval run --out folder)")
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise PromptDriveError(f"{path}: unreadable ({e})") from None
        if not isinstance(data, dict) or not isinstance(data.get("_checkpoint"), dict) or not isinstance(
                data.get("promptdrive"), dict):
            raise PromptDriveError(f"{path}: not the results.json of pd-eval run (no _checkpoint and promptdrive "
                                   "sections)")
        verify_results(path, data)
        out.append(data)
    return out


def method_of(meta: dict) -> str:
    """The agent's name, with the expert's version where the results record it."""
    name = meta["agent"]["name"]
    if name in PRIVILEGED:
        return f"{name} (privileged)"
    return f"{name} v{meta['expert_version']}" if name == "expert" and "expert_version" in meta else name


def _label(data: dict) -> str:
    meta = data["promptdrive"]
    return f"{method_of(meta)} ({meta['benchmark']} v{meta['benchmark_version']})"


def rows_of(results: list[dict]) -> list[dict]:
    """The table's row of each evaluation's results (load_results)."""
    rows = []
    for data in results:
        g, meta = data["_checkpoint"]["global_record"], data["promptdrive"]
        m, s, inf = g["scores_mean"], seed_std(g), g["infractions"]
        rows.append({
            "method": method_of(meta), "benchmark": f"{meta['benchmark']} v{meta['benchmark_version']}",
            "seeds": len(meta["seeds"]),
            "DS": f"{m['score_composed']:.2f} ± {s['score_composed']:.2f}",
            "RC": f"{m['score_route']:.2f} ± {s['score_route']:.2f}",
            "IS": f"{m['score_penalty']:.3f} ± {s['score_penalty']:.3f}",
            "collisions/km": f"{sum(inf[k] for k in COLLISIONS):.3f}",
            "red lights/km": f"{inf['red_light']:.3f}", "off-road/km": f"{inf['outside_route_lanes']:.3f}",
            "success %": f"{100 * g['success_rate']:.1f}",
            "routes": f"{data['_checkpoint']['progress'][0]}/{data['_checkpoint']['progress'][1]}",
            # Table II's modes: how often the LM was asked again, and how often it corrected the driver.
            "LM re-queries / corrections / calls": (
                f"{g.get('requeries', 0)} / {g.get('uncertainty_triggers', 0)} / "
                f"{sum(r.get('agent_calls', 0) for r in data['_checkpoint']['records'])}"),
            "latency p50 / p95 [ms]": (f"{g['agent_latency_p50_ms']:.1f} / {g.get('agent_latency_p95_ms') or 0:.1f}"
                                       if g.get("agent_latency_p50_ms") is not None else "—"),
            "wall [min]": f"{meta.get('wall_time_s', 0.0) / 60:.1f}",
        })
    return rows


PLOTS = OutputKind("plots folder", "one holds only the PNGs of pd-eval table --plots",
                   lambda folder: all(f.suffix == ".png" for f in folder.iterdir()))


def is_table_csv(path: Path) -> bool:
    """A CSV that pd-eval table wrote (its header is the table's columns): only such a file is replaced."""
    try:
        with open(path, encoding="utf-8") as f:
            return f.readline().strip() == ",".join(COLUMNS)
    except (OSError, UnicodeDecodeError):
        return False


def ability_rows(data: list[dict]) -> tuple[list[str], list[dict]]:
    """The abilities any of the results (load_results) met (in ABILITIES' order), and per evaluation its method and,
    per ability, "passed/encounters (rate %)" ("—" where it met none)."""
    scores = [d["_checkpoint"]["global_record"].get("abilities", {}) for d in data]
    kinds = [k for k in ABILITIES if any(k in s for s in scores)]
    rows = []
    for d, s in zip(data, scores):
        row = {"method": method_of(d["promptdrive"])}
        for k in kinds:
            row[k] = f"{s[k]['passed']}/{s[k]['encounters']} ({100 * s[k]['rate']:.0f} %)" if k in s else "—"
        rows.append(row)
    return kinds, rows


def table(evals: list[Path], csv_path: Path | None = None) -> str:
    results = load_results(evals)
    rows = rows_of(results)
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(str(r[c]) for c in COLUMNS) + " |" for r in rows]
    kinds, abilities = ability_rows(results)
    if kinds:  # Bench2Drive's view: encounters passed without an infraction, per ability
        lines += ["", "| method | " + " | ".join(ABILITY_LABELS[k] for k in kinds) + " |",
                  "|" + "---|" * (len(kinds) + 1)]
        lines += ["| " + " | ".join([a["method"], *(a[k] for k in kinds)]) + " |" for a in abilities]
    if csv_path is not None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
        write_atomic(Path(csv_path), buf.getvalue())
    return "\n".join(lines)


def plot(evals: list[Path], folder: Path) -> list[Path]:
    """Per-town DS and infractions per km by kind, one bar per evaluation: ds_per_town.png, infractions.png."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise PromptDriveError("--plots needs matplotlib (pip install 'promptdrive[train]')") from None
    import numpy as np

    data = load_results(evals)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    labels = [_label(d) for d in data]
    # Two evaluations of one agent on one benchmark (before and after a change) are told apart by their folders.
    labels = [f"{label} {Path(e).name}" if labels.count(label) > 1 else label for label, e in zip(labels, evals)]
    records = [d["_checkpoint"]["global_record"] for d in data]

    def bars(name: str, groups: list[str], values, ylabel: str, title: str, ylim=None, log=False) -> Path:
        """One bar per evaluation in each group; values(record, group) gives its height."""
        fig, ax = plt.subplots(figsize=(max(6, 1.1 * len(groups) + 2), 4))
        width = 0.8 / max(len(data), 1)
        for k, (record, label) in enumerate(zip(records, labels)):
            ax.bar(np.arange(len(groups)) + k * width, [values(record, g) for g in groups], width, label=label)
        ax.set_xticks(np.arange(len(groups)) + width * (len(data) - 1) / 2, groups, rotation=30, ha="right")
        ax.set_ylabel(ylabel)
        if ylim:
            ax.set_ylim(*ylim)
        if log:  # linear to 0.1, logarithmic above: a car that barely drives has hundreds of events per km
            ax.set_yscale("symlog", linthresh=0.1)
        ax.legend(fontsize=8)
        ax.set_title(title)
        fig.tight_layout()
        fig.savefig(folder / name, dpi=110)
        plt.close(fig)
        return folder / name

    towns = sorted({t for r in records for t in r["per_town"]})
    return [
        bars("ds_per_town.png", towns, lambda r, t: r["per_town"].get(t, {}).get("score_composed", 0.0),
             "driving score (mean over seeds)", "DS per town", (0, 100)),
        bars("infractions.png", list(_KIND_OF),
             lambda r, name: r["infractions"].get(_KIND_OF[name], 0.0), "per km (log above 0.1)",
             "Infractions per km", log=True),
    ]
