"""pd-describe end to end: a real run compiled into shards that pyarrow, DuckDB, Polars and Hugging Face read."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.datasets.format import CorpusVersionError, open_corpus
from promptdrive.descriptor.pd_describe import main


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("describe") / "run"
    collect(CollectConfig(routes=2, towns=["grid-small-v1"], route_length=100.0, seed=11), out, 1, quiet=True)
    return out


@pytest.fixture(scope="module")
def corpus(run):
    out = run.parent / "corpus"
    assert main([str(run), "--out", str(out), "--quiet", "--workers", "2"]) == 0
    return out


def shards(corpus):
    return sorted((corpus / "data").glob("*.parquet"))


def test_info_card_and_shards(corpus, run):
    info = open_corpus(corpus)
    rows = sum(json.loads(p.read_text())["frames"] for p in (run / "routes").glob("*.json"))
    assert sum(info.counts.values()) == rows == sum(s["rows"] for s in info.shards)
    assert {s["path"] for s in info.shards} == {str(p.relative_to(corpus)) for p in shards(corpus)}
    assert set(info.templates) == {"system", "prompt", "target"}
    card = (corpus / "README.md").read_text()
    assert card.startswith("---\n") and "configs:" in card and "data/train-*.parquet" in card
    table = pq.read_table(shards(corpus)[0])
    assert table.column("task").to_pylist()[0] == 1 and table.column("uncertainty").null_count == table.num_rows
    assert table.schema.metadata[b"huggingface"]


@pytest.fixture(scope="module")
def expected_rows(corpus):
    """(sample_id, prompt, target) of every row, as the shards hold them (read with pyarrow.parquet)."""
    rows = []
    for shard in shards(corpus):
        t = pq.read_table(shard, columns=["sample_id", "prompt", "target"])
        rows += zip(*(t.column(c).to_pylist() for c in ("sample_id", "prompt", "target")))
    assert rows
    return sorted(rows)


def test_pyarrow_dataset_reads_the_rows(corpus, expected_rows):
    import pyarrow.dataset as ds

    t = ds.dataset(corpus / "data", format="parquet").to_table(columns=["sample_id", "prompt", "target"])
    assert sorted(zip(*(t.column(c).to_pylist() for c in ("sample_id", "prompt", "target")))) == expected_rows


def test_duckdb_reads_the_rows(corpus, expected_rows):
    import duckdb

    got = duckdb.sql(f"SELECT sample_id, prompt, target FROM '{corpus}/data/*.parquet'").fetchall()
    assert sorted(got) == expected_rows


def test_polars_reads_the_rows(corpus, expected_rows):
    import polars as pl

    got = pl.scan_parquet(f"{corpus}/data/*.parquet").select("sample_id", "prompt", "target").collect()
    assert sorted(got.iter_rows()) == expected_rows


def test_hugging_face_datasets_reads_the_rows_and_decodes_the_camera(corpus, expected_rows):
    from datasets import load_dataset

    hf = load_dataset("parquet", data_files={"train": str(corpus / "data" / "train-*.parquet")})["train"]
    assert sorted(zip(hf["sample_id"], hf["prompt"], hf["target"])) == expected_rows  # every row is train here
    assert hf[0]["camera"].size == (704, 160)  # a PIL image
    folder = load_dataset(str(corpus))["train"]  # the folder, through the card's configs
    assert folder.num_rows == hf.num_rows


def test_sensor_columns_round_trip(corpus, run):
    from promptdrive.collector.reader import RouteLog

    frame = next(RouteLog(run / "routes" / "route-00000.mcap").frames())
    row = pq.read_table(shards(corpus)[0]).slice(0, 1).to_pylist()[0]
    assert row["sample_id"].endswith("00000/00000")
    assert row["camera"]["bytes"] == frame.camera_jpeg
    assert np.array_equal(np.frombuffer(row["lidar_range_cm"], "<u2").reshape(32, 720), frame.range_cm)
    grid = np.frombuffer(row["lidar_bev"], np.uint8).reshape(2, 256, 256)
    assert grid[0].sum() > 0 and grid.max() <= 5
    assert np.asarray(row["waypoints"]) == pytest.approx(np.asarray(frame.waypoints), abs=1e-6)  # float32


def test_rebuild_is_byte_identical_whatever_the_workers(corpus, run, tmp_path):
    again = tmp_path / "again"
    assert main([str(run), "--out", str(again), "--quiet", "--workers", "1"]) == 0
    for a in shards(corpus):
        assert a.read_bytes() == (again / a.relative_to(corpus)).read_bytes()
    assert (corpus / "info.json").read_text().replace(str(corpus), "") == \
        (again / "info.json").read_text().replace(str(again), "")


def test_a_corrupt_log_is_skipped_and_reported(run, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    log = broken / "routes" / "route-00001.mcap"
    log.write_bytes(log.read_bytes()[:5000])
    assert main([str(broken), "--out", str(tmp_path / "c"), "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "route-00001.mcap" in err and "skipped" in err
    info = open_corpus(tmp_path / "c")
    assert [Path(s["path"]).name for s in info.skipped_logs] == ["route-00001.mcap"]
    # Skipped whole: only the readable route's frames are in the corpus.
    assert sum(info.counts.values()) == json.loads((run / "routes" / "route-00000.json").read_text())["frames"]


def test_an_old_corpus_names_the_way_to_rebuild(corpus, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(corpus, old)
    info = json.loads((old / "info.json").read_text())
    info["version"] = "0.9"
    (old / "info.json").write_text(json.dumps(info))
    with pytest.raises(CorpusVersionError, match="pd-describe"):
        open_corpus(old)


def test_one_frame_is_shown_for_a_template_writer(run, capsys):
    assert main([str(run / "routes" / "route-00000.mcap"), "--frame", "3", "--json"]) == 0
    out = capsys.readouterr().out
    assert "[prompt]\n<mm_tokens>" in out and "[target]" in out and '"sample_id": "run/00000/00003"' in out


@pytest.mark.parametrize("argv, needle", [
    (["nowhere"], "not a run folder"),
    (["nowhere.mcap", "--frame", "1"], "needs a route log"),
])
def test_bad_input_exits_2(argv, needle, capsys, tmp_path):
    assert main([str(tmp_path / argv[0]), *argv[1:]]) == 2
    assert needle in capsys.readouterr().err
