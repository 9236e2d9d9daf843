"""The dataset card (issue 15): statistics counted from the shards, the YAML header the Hub reads, every column
documented, deterministic plots, and the plan of a Hugging Face upload."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.datasets import card as card_module
from promptdrive.datasets.card import (
    PLOTS, STAT_COLUMNS, count, statistics_text, upload_command, upload_plan, write_card,
)
from promptdrive.datasets.format import (
    COLUMN_DOCS, SCHEMA, SPLITS, TASKS, CorpusInfo, CorpusIntegrityError, features_of, features_yaml, open_corpus,
    size_category, struct_fields,
)
from promptdrive.descriptor.pd_describe import main

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("card") / "run"
    collect(CollectConfig(routes=2, towns=["grid-small-v1"], route_length=100.0, seed=11), out, 1, quiet=True)
    return out


@pytest.fixture(scope="module")
def corpus(run):
    out = run.parent / "first" / "corpus"
    assert main([str(run), "--out", str(out), "--quiet", "--workers", "2"]) == 0
    return out


def card_of(folder: Path) -> str:
    return (folder / "README.md").read_text()


def tables(card: str) -> dict[str, dict[str, dict[str, str]]]:
    """The Statistics section's tables: title (the line before it, "" for the first) -> row label -> column -> cell."""
    section = card.split("## Statistics", 1)[1].split("\n## ", 1)[0].splitlines()
    out, title, i = {}, "", 0
    while i < len(section):
        line = section[i]
        if line.startswith("| "):
            head = [c.strip() for c in line.strip("|").split("|")]
            rows = {}
            i += 2  # past the rule
            while i < len(section) and section[i].startswith("| "):
                cells = [c.strip() for c in section[i].strip("|").split("|")]
                rows[cells[0]] = dict(zip(head[1:], cells[1:]))
                i += 1
            out[title] = rows
            title = None
        else:
            if line.strip() and title is None:
                title = line.strip()
            i += 1
    return out


def expected_tables(shard_paths: list[Path]) -> dict[str, dict[str, dict[str, str]]]:
    """The same tables, computed independently with pyarrow over whole shards (small here)."""
    t = pa.concat_tables([pq.read_table(p, columns=list(STAT_COLUMNS)) for p in shard_paths])
    splits = [s for s in SPLITS if pc.sum(pc.equal(t["split"], s)).as_py()]
    cols = splits + ["all"]
    frames = t.filter(pc.equal(t["task"], 1))

    def per(table, fn):
        return {c: fn(table if c == "all" else table.filter(pc.equal(table["split"], c))) for c in cols}

    def share(mask_of):
        return lambda f: f"{pc.sum(mask_of(f)).as_py() / f.num_rows:.3f}" if f.num_rows else "—"

    def held_stop(f):
        return pc.and_(pc.less(f["speed"], 0.3), pc.greater(f["prev_brake"], 0.5))

    def routes(table):
        return str(table.group_by(["run", "town", "route"]).aggregate([]).num_rows)

    main_table = {
        "rows": per(t, lambda x: str(x.num_rows)),
        "frames": per(frames, lambda x: str(x.num_rows)),
        "routes": per(t, routes),
        "brake share": per(frames, share(lambda f: pc.greater(f["brake"], 0))),
        "stop share": per(frames, share(lambda f: pc.less(f["speed"], 0.3))),
        "held stops": per(frames, share(held_stop)),
        "drive-offs of held stops": per(frames, lambda f: share(lambda h: pc.greater(h["throttle"], 0))(
            f.filter(held_stop(f)))),
        "mean speed [m/s]": per(frames, lambda f: f"{pc.mean(f['speed'].cast(pa.float64())).as_py():.2f}"
                                if f.num_rows else "—"),
    }
    out = {"": main_table}
    for g in ("town", "weather", "command", "task"):
        counts = t.group_by([g, "split"]).aggregate([("split", "count")]).to_pylist()
        rows = {}
        for value in sorted({r[g] for r in counts}, key=lambda v: (v is None, v)):
            label = f"{value} ({TASKS[value]})" if g == "task" else ("(null)" if value is None else str(value))
            by_split = {r["split"]: r["split_count"] for r in counts if r[g] == value}
            rows[label] = {c: str(sum(by_split.values()) if c == "all" else by_split.get(c, 0)) for c in cols}
        out[f"Rows per {g}:"] = rows
    return out


def test_the_card_statistics_are_the_shards_counts(corpus):
    info = open_corpus(corpus)
    assert tables(card_of(corpus)) == expected_tables([corpus / s["path"] for s in info.shards])


def synthetic_rows(n: int) -> pa.Table:
    """STAT_COLUMNS rows over three splits, three tasks and two towns, a null weather among them."""
    split = [SPLITS[i % 3] for i in range(n)]
    return pa.table({
        "town": [("a-town", "b-town")[i % 2] for i in range(n)],
        "weather": [None if i % 11 == 0 else ("rain", "clear_noon")[i % 4 == 0] for i in range(n)],
        "command": [("follow_lane", "left", "right")[i % 5 % 3] for i in range(n)],
        "task": pa.array([1 if i % 4 else (2, 3)[i % 8 == 0] for i in range(n)], pa.int8()),
        "split": split,
        "route": pa.array([i % 7 for i in range(n)], pa.int32()),
        "run": ["r"] * n,
        "speed": pa.array([(i * 0.37) % 9 for i in range(n)], pa.float32()),
        "steer": pa.array([((i * 0.13) % 2.4) - 1.2 for i in range(n)], pa.float32()),  # beyond ±1: clipped
        "throttle": pa.array([(i % 3) / 2 for i in range(n)], pa.float32()),
        "brake": pa.array([(i % 5 == 0) * 0.5 for i in range(n)], pa.float32()),
        "prev_brake": pa.array([(i % 2 == 0) * 0.8 for i in range(n)], pa.float32()),  # held where stopped
        "x": pa.array([i * 0.7 for i in range(n)], pa.float32()),
        "y": pa.array([(i % 13) * 1.1 for i in range(n)], pa.float32()),
    })


def test_statistics_over_splits_and_tasks_stream_by_row_group(tmp_path, monkeypatch):
    """Three splits, tasks 1-3 (frames are task-1 rows only), a null weather, shards of several row groups: the
    same tables as pyarrow's, read by row group and the statistics' columns only."""
    table = synthetic_rows(700)
    shards = []
    for split in SPLITS:
        rel = f"data/{split}-00000.parquet"
        (tmp_path / "data").mkdir(exist_ok=True)
        pq.write_table(table.filter(pc.equal(table["split"], split)), tmp_path / rel, row_group_size=50)
        shards.append({"path": rel, "split": split})
    reads = []
    real = pq.ParquetFile.read_row_group
    monkeypatch.setattr(pq.ParquetFile, "read_row_group",
                        lambda self, i, columns=None, **kw: reads.append(columns) or real(self, i, columns, **kw))
    stats = count(tmp_path, CorpusInfo(shards=shards))
    groups = sum(pq.ParquetFile(tmp_path / s["path"]).num_row_groups for s in shards)
    assert len(reads) == groups > 3 and all(c == list(STAT_COLUMNS) for c in reads)
    card = "\n".join(statistics_text(stats, plots={}))
    assert tables(card) == expected_tables([tmp_path / s["path"] for s in shards])
    assert sum(stats.control_hist["steer"]) == sum(stats.frames.values())  # out-of-range steer clipped, counted


def test_the_yaml_header_is_the_hubs(corpus):
    yaml = pytest.importorskip("yaml")
    card = card_of(corpus)
    assert card.startswith("---\n")
    header = yaml.safe_load(card.split("---\n", 2)[1])
    info = open_corpus(corpus)
    rows = sum(info.counts.values())
    assert header["language"] == ["en"] and header["pretty_name"] == f"PromptDrive {corpus.name}"
    assert header["size_categories"] == [size_category(rows)] == ["n<1K" if rows < 1000 else "1K<n<10K"]
    features = header["dataset_info"]["features"]
    assert [f["name"] for f in features] == SCHEMA.names
    assert header["dataset_info"]["splits"] == [{"name": s, "num_bytes": sum(sh["bytes"] for sh in info.shards
                                                                              if sh["split"] == s),
                                                 "num_examples": n} for s, n in info.counts.items() if n]
    assert header["configs"][0]["data_files"][0]["path"] == "data/train-*.parquet"


def test_the_features_are_hugging_faces_yaml_of_features_of(corpus):
    """Hugging Face `datasets` writes features_of() as the card does, and reads the card's back to them."""
    yaml = pytest.importorskip("yaml")
    datasets = pytest.importorskip("datasets")
    expected = datasets.Features.from_dict(features_of())
    assert features_yaml() == expected._to_yaml_list()
    features = yaml.safe_load(card_of(corpus).split("---\n", 2)[1])["dataset_info"]["features"]
    assert datasets.Features._from_yaml_list(features) == expected


@pytest.mark.parametrize("rows, bucket", [(0, "n<1K"), (999, "n<1K"), (1000, "1K<n<10K"), (123_456, "100K<n<1M"),
                                          (10**12, "n>1T")])
def test_size_categories(rows, bucket):
    assert size_category(rows) == bucket


def test_column_docs_cover_every_column_and_struct_field(corpus):
    assert set(COLUMN_DOCS) == set(SCHEMA.names) | {name for name, _ in struct_fields()}
    assert all(doc.meaning for doc in COLUMN_DOCS.values())
    card = card_of(corpus)
    for name in COLUMN_DOCS:
        assert f"| `{name}` |" in card
    row = next(line for line in card.splitlines() if line.startswith("| `lidar_range_cm` |"))
    assert "uint16 **little-endian**" in row and "row 0 the lowest beam" in row and "| cm, 0 = no return |" in row
    steer = next(line for line in card.splitlines() if line.startswith("| `steer` |"))
    assert "+ = left (CARLA's is −)" in steer
    assert "lane_index` 0 is the rightmost" in card and "0 = the rightmost lane" in card


def test_the_plots_are_pngs_without_a_version_stamp(corpus):
    card = card_of(corpus)
    for path in PLOTS.values():
        data = (corpus / path).read_bytes()
        assert data.startswith(PNG_MAGIC) and b"Matplotlib" not in data
        assert f"]({path})" in card


def test_a_rebuild_gives_a_byte_identical_card_and_plots(corpus, run):
    """Rebuilt in another process (another hash seed, one worker) to a folder of the same name."""
    again = run.parent / "again" / corpus.name
    code = ("import sys; from promptdrive.descriptor.pd_describe import main; "
            f"sys.exit(main([{str(run)!r}, '--out', {str(again)!r}, '--quiet', '--workers', '1']))")
    subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONHASHSEED": "7"})
    for path in ("README.md", *PLOTS.values()):
        assert (corpus / path).read_bytes() == (again / path).read_bytes(), path


def test_without_matplotlib_the_card_says_so(corpus, tmp_path, monkeypatch):
    folder = tmp_path / corpus.name
    shutil.copytree(corpus, folder)
    shutil.rmtree(folder / "card")
    for module in ("matplotlib", "matplotlib.style", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, module, None)  # import fails
    write_card(folder, open_corpus(folder), folder.name)
    card = card_of(folder)
    assert "Plots: not drawn (matplotlib is not installed" in card and "card/speed.png" not in card
    assert not (folder / "card").exists()
    assert tables(card) == tables(card_of(corpus))  # the statistics are there all the same
    assert [p for p, _ in upload_plan(folder)] == ["README.md", "info.json",
                                                    *(s["path"] for s in open_corpus(folder).shards)]


def test_the_upload_plan_is_the_card_info_shards_and_plots_only(corpus, tmp_path, capsys):
    folder = tmp_path / "corpus"
    shutil.copytree(corpus, folder)
    shard = open_corpus(folder).shards[0]["path"]
    for junk in (f"{shard}.tmp-123", "README.md.tmp-9", "notes.txt", "data/stray.txt", "card/draft.png.tmp-1",
                 ".cache/huggingface/upload.lock"):
        (folder / junk).parent.mkdir(parents=True, exist_ok=True)
        (folder / junk).write_bytes(b"x")
    plan = upload_plan(folder)
    info = open_corpus(folder)
    assert [p for p, _ in plan] == ["README.md", "info.json", *(s["path"] for s in info.shards), *PLOTS.values()]
    assert all(size == (folder / p).stat().st_size for p, size in plan)
    command = upload_command(folder, "me/promptdrive-corpus")
    compile(command, "<upload>", "exec")
    assert "repo_type='dataset'" in command and "repo_id='me/promptdrive-corpus'" in command
    hub = pytest.importorskip("huggingface_hub.utils")
    # What upload_folder would pick with those allow_patterns (its own filter): the plan, nothing more.
    files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
    assert sorted(hub.filter_repo_objects(files, allow_patterns=[p for p, _ in plan])) == sorted(p for p, _ in plan)
    assert card_module.main(["--upload-plan", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "HfApi().upload_folder(" in out and f"in {len(plan)} files" in out and "notes.txt" not in out


def test_the_upload_plan_refuses_a_damaged_corpus(corpus, tmp_path, capsys):
    folder = tmp_path / "damaged"
    shutil.copytree(corpus, folder)
    shard = folder / open_corpus(folder).shards[0]["path"]
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(CorpusIntegrityError):
        upload_plan(folder)
    assert card_module.main(["--upload-plan", str(folder)]) == 2
    assert "info.json lists" in capsys.readouterr().err
