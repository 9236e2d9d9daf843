"""pd-describe end to end: a real run compiled into shards that pyarrow, DuckDB, Polars and Hugging Face read."""

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.datasets.format import CorpusVersionError, open_corpus
from promptdrive.descriptor.lint import SAMPLE_LOGS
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
    assert set(info.templates) == {"system", "prompt", "target", "requery", "correction", "correction_target",
                                   "instruction", "instruction_answer"}
    card = (corpus / "README.md").read_text()
    assert card.startswith("---\n") and "configs:" in card and "data/train-*.parquet" in card
    table = pq.read_table(shards(corpus)[0])
    assert table.column("task").to_pylist()[0] == 1 and table.column("error").null_count == table.num_rows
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

    cache = str(corpus.parent / "hf-cache")  # its own: the shared cache can hand back another run's rows
    hf = load_dataset("parquet", data_files={"train": str(corpus / "data" / "train-*.parquet")},
                      cache_dir=cache)["train"]
    assert sorted(zip(hf["sample_id"], hf["prompt"], hf["target"])) == expected_rows  # every row is train here
    assert hf[0]["camera"].size == (704, 160)  # a PIL image
    folder = load_dataset(str(corpus), cache_dir=cache)["train"]  # the folder, through the card's configs
    assert folder.num_rows == hf.num_rows


def test_sensor_columns_round_trip(corpus, run):
    from promptdrive.collector.reader import RouteLog

    frame = next(RouteLog(run / "routes" / "route-00000.mcap").frames())
    row = pq.read_table(shards(corpus)[0]).slice(0, 1).to_pylist()[0]
    assert row["sample_id"].endswith("00000/00000")
    assert row["camera"]["bytes"] == frame.camera_jpeg
    assert np.array_equal(np.frombuffer(row["lidar_range_cm"], "<u2").reshape(32, 720), frame.range_cm)
    assert row["lidar_bev"] is None  # made with --bev only
    assert row["log_time_ns"] == frame.log_time_ns
    assert np.asarray(row["waypoints"]) == pytest.approx(np.asarray(frame.waypoints), abs=1e-6)  # float32


def test_rebuild_is_byte_identical_whatever_the_workers(corpus, run, tmp_path):
    again = tmp_path / "again"
    assert main([str(run), "--out", str(again), "--quiet", "--workers", "1"]) == 0
    for a in shards(corpus):
        assert a.read_bytes() == (again / a.relative_to(corpus)).read_bytes()
    assert (corpus / "info.json").read_text().replace(str(corpus), "") == \
        (again / "info.json").read_text().replace(str(again), "")


def test_a_rebuild_in_place_keeps_the_users_files_and_says_so(corpus, run, tmp_path, capsys):
    out = tmp_path / "c"
    shutil.copytree(corpus, out)
    (out / "notes.md").write_text("my notes\n")
    (out / "data" / "mine.csv").write_text("a,b\n")
    (out / "data" / "validation-00099.parquet").write_bytes(b"a shard of an earlier build")  # ours: replaced
    capsys.readouterr()
    assert main([str(run), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    assert f"pd-describe: {out}: kept 2 file(s) it did not write (yours): data/mine.csv, notes.md" in \
        capsys.readouterr().err
    assert (out / "notes.md").read_text() == "my notes\n" and (out / "data" / "mine.csv").read_text() == "a,b\n"
    assert not (out / "data" / "validation-00099.parquet").exists()
    assert [a.read_bytes() for a in shards(corpus)] == [(out / a.relative_to(corpus)).read_bytes()
                                                      for a in shards(corpus)]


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


def test_a_frame_the_log_does_not_hold_exits_2(capsys):
    assert main([str(SAMPLE_LOGS[0]), "--frame", "99999"]) == 2
    err = capsys.readouterr().err
    assert "no frame 99999" in err and "Traceback" not in err, err


def test_a_bug_is_not_reported_as_bad_input(monkeypatch, capsys):
    # Only a PromptDriveError is bad input: a plain ValueError from inside is a bug and keeps its traceback.
    from promptdrive.descriptor import describe

    def broken_facts_of(frame):
        raise ValueError("a bug in facts_of")

    monkeypatch.setattr(describe, "facts_of", broken_facts_of)
    with pytest.raises(ValueError, match="a bug in facts_of") as raised:
        main([str(SAMPLE_LOGS[0]), "--frame", "0"])
    assert raised.traceback[-1].name == "broken_facts_of"  # the frame that raised, not a re-raise
    assert "pd-describe: error" not in capsys.readouterr().err


# --- the sensor columns, the fast paths, the shard writer -----------------------------------------------------------
def test_the_bev_column_is_null_by_default_and_the_reference_bev_with_the_flag(corpus, run, tmp_path):
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.sensors.lidar import LidarSpec, bev, decode_ranges, points_from_ranges

    plain = pq.read_table(shards(corpus)[0], columns=["lidar_bev", "lidar_range_cm"])
    assert plain.column("lidar_bev").null_count == plain.num_rows and plain.column("lidar_range_cm").null_count == 0
    assert not open_corpus(corpus).bev
    assert main([str(run), "--out", str(tmp_path / "bev"), "--quiet", "--workers", "1", "--bev"]) == 0
    assert open_corpus(tmp_path / "bev").bev
    spec = LidarSpec()
    frames = list(RouteLog(run / "routes" / "route-00000.mcap").frames())
    table = pq.read_table(shards(tmp_path / "bev")[0], columns=["sample_id", "lidar_bev"]).slice(0, len(frames))
    for frame, sample, got in zip(frames, table.column("sample_id").to_pylist(), table.column("lidar_bev").to_pylist()):
        assert sample.endswith(f"00000/{frame.index:05d}")
        assert got == bev(points_from_ranges(spec, decode_ranges(frame.range_cm))).tobytes()


# --- the geometry the data carries ----------------------------------------------------------------------------------
# A LiDAR other than the collector's default: another beam and column count, field of view, range and mount.
OTHER_LIDAR = dict(beams=16, azimuths=360, fov_down_deg=-30.0, fov_up_deg=10.0, max_range=40.0, x=0.4, y=0.1, z=1.9)


@pytest.fixture(scope="module")
def other_run(tmp_path_factory):
    """A real run recorded with OTHER_LIDAR: the runner's rig for `--sensors all` is one built with it."""
    from promptdrive.collector import runner
    from promptdrive.collector.sensors.codecs import LidarSpec
    from promptdrive.collector.sensors.rig import SensorRig

    out = tmp_path_factory.mktemp("other") / "run"
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(runner._RIGS, "all", SensorRig("all", LidarSpec(**OTHER_LIDAR)))
        collect(CollectConfig(routes=1, towns=["grid-small-v1"], route_length=100.0, seed=12), out, 1, quiet=True)
    return out


def test_stood_s_is_the_time_the_car_had_stood_in_its_log(corpus, run):
    """4.2's self status: 0 while the car moves, and where it stands the time since it stopped, over every frame
    of the log (those the sampling drops count too)."""
    from promptdrive.collector.reader import RouteLog
    from promptdrive.common.definitions import STANDING_SPEED, StandingClock

    rows = pa.concat_tables([pq.read_table(p, columns=["log", "frame", "speed", "stood_s", "task"])
                             for p in shards(corpus)]).to_pylist()
    assert all(r["stood_s"] == 0.0 for r in rows if r["speed"] >= STANDING_SPEED)
    standing = 0
    for name in sorted({r["log"] for r in rows}):
        clock = StandingClock()
        expected = {f.index: clock.update(f.time, f.ego.speed) for f in RouteLog(run / name).frames(sensors=False)}
        for r in (r for r in rows if r["log"] == name):
            assert r["stood_s"] == pytest.approx(expected[r["frame"]], abs=1e-5)
            standing += r["stood_s"] > 0
    assert standing > 0  # the routes start from rest and meet lights: some rows stand a while


def test_info_json_carries_the_logs_calibration_and_the_command_vocabulary(corpus, run):
    from dataclasses import asdict

    from promptdrive.collector.reader import RouteLog
    from promptdrive.common.definitions import COMMANDS
    from promptdrive.collector.sensors.codecs import BevGrid, CameraLayout, LidarSpec, decode_jpeg, range_image

    info = open_corpus(corpus)
    assert info.version == "4.2" and info.waypoints == {"count": 4, "dt": 0.5}
    for log in sorted((run / "routes").glob("*.mcap")):
        assert info.sensors == RouteLog(log).sensors  # the promptdrive.sensors record, as the log holds it
    assert set(info.sensors) == {"camera", "lidar"} and info.sensors["lidar"]["beams"] == 32
    assert info.commands == {str(i): name for name, i in COMMANDS.items()}
    assert info.bev_grid == asdict(BevGrid())
    # The geometry info.json gives decodes the rows.
    spec = LidarSpec.from_calibration(info.sensors["lidar"])
    camera = CameraLayout.from_calibration(info.sensors["camera"])
    row = pq.read_table(shards(corpus)[0]).slice(0, 1).to_pylist()[0]
    assert range_image(row["lidar_range_cm"], spec).shape == (32, 720)
    assert decode_jpeg(row["camera"]["bytes"], camera).shape == (160, 704, 3)
    card = (corpus / "README.md").read_text()
    assert "`lidar_range_cm` is (32, 720)" in card and "follow_lane (4)" in card and "160×704 JPEG" in card


def test_a_run_of_another_lidar_gives_a_corpus_of_its_own_geometry(other_run, tmp_path):
    """info.json records the run's own LiDAR, and the BEV column is decoded with it (the collector's default
    LiDAR could not even read these range images)."""
    from promptdrive.collector.reader import RouteLog
    from promptdrive.collector.sensors.codecs import LidarSpec, bev_from_range_cm, range_image

    out = tmp_path / "other"
    assert main([str(other_run), "--out", str(out), "--quiet", "--bev"]) == 0
    info = open_corpus(out)
    log = RouteLog(other_run / "routes" / "route-00000.mcap")
    other = LidarSpec(**OTHER_LIDAR)
    assert info.sensors == log.sensors and info.sensors["lidar"] == other.calibration()
    frames = {f.log_time_ns: f.range_cm for f in log.frames()}
    table = pq.read_table(shards(out)[0], columns=["log_time_ns", "lidar_range_cm", "lidar_bev"]).to_pylist()
    assert len(table) == len(frames)
    for row in table:
        ranges = range_image(row["lidar_range_cm"], other)
        assert np.array_equal(ranges, frames[row["log_time_ns"]]) and ranges.shape == (16, 360)
        assert row["lidar_bev"] == bev_from_range_cm(other, ranges).tobytes()
    assert "`lidar_range_cm` is (16, 360)" in (out / "README.md").read_text()


def test_a_build_over_logs_of_two_calibrations_is_refused_naming_them(run, other_run, tmp_path, capsys):
    mixed = tmp_path / "mixed"
    (mixed / "routes").mkdir(parents=True)
    for log in sorted((run / "routes").glob("*.mcap")):
        shutil.copy(log, mixed / "routes" / log.name)
    shutil.copy(other_run / "routes" / "route-00000.mcap", mixed / "routes" / "route-00002.mcap")
    out = tmp_path / "corpus"
    assert main([str(mixed), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "2 different sensor calibrations" in err and "one corpus has one geometry" in err, err
    assert "route-00000.mcap, route-00001.mcap record one" in err and "route-00002.mcap records another" in err
    assert "lidar.beams" in err and "lidar.z" in err and "camera" not in err.split("differing in")[1]
    assert "Traceback" not in err
    assert not out.exists() and not (tmp_path / "corpus.partial").exists()  # refused before any work


def test_fast_bev_matches_the_reference_bit_for_bit():
    """bev_from_range_cm == bev(points_from_ranges(decode_ranges(.))) on cast scenes (with rain), random images
    (any uint16, returns beyond max_range included), other grids and another LiDAR."""
    from promptdrive.collector.sensors.lidar import (
        LidarSpec, bev, bev_from_range_cm, cast, decode_ranges, encode_ranges, points_from_ranges,
    )

    rng = np.random.default_rng(4)
    spec = LidarSpec()
    images = []
    for _ in range(20):
        n = 40
        boxes = np.c_[rng.uniform(-20, 40, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n),
                      rng.uniform(0.5, 6, n), rng.uniform(0.5, 3, n), rng.uniform(0.3, 4, n)]
        images.append(encode_ranges(cast(spec, boxes, dropout=0.1, noise_std=0.05, rng=rng)))
        images.append(rng.integers(0, 65536, (32, 720)).astype(np.uint16))
        images.append((rng.integers(1, 6000, (32, 720)) * (rng.random((32, 720)) < 0.7)).astype(np.uint16))

    def reference(s, c, **kw):
        return bev(points_from_ranges(s, decode_ranges(c)), **kw)

    for c in images:
        assert np.array_equal(bev_from_range_cm(spec, c), reference(spec, c))
    for kw in ({"pixels_per_m": 5.0, "ahead_m": 40.0, "side_m": 20.0, "split_height": 0.5, "clip": 3},
               {"pixels_per_m": 3.3, "ahead_m": 33.3, "side_m": 7.7, "clip": 255}):
        for c in images[::4]:
            assert np.array_equal(bev_from_range_cm(spec, c, **kw), reference(spec, c, **kw))
    other = LidarSpec(beams=16, azimuths=360, x=-2.0, y=0.5, z=1.8)
    for _ in range(10):
        c = rng.integers(0, 5000, (16, 360)).astype(np.uint16)
        assert np.array_equal(bev_from_range_cm(other, c), reference(other, c))


def test_the_reader_gives_the_messages_mcap_gives(run):
    from mcap.reader import make_reader

    from promptdrive.collector import reader

    topics = (*reader.FRAME_TOPICS, *reader.SENSOR_TOPICS, reader.TOPIC_INFRACTION, reader.TOPIC_SUMMARY)
    for path in sorted((run / "routes").glob("*.mcap")):
        with open(path, "rb") as f:
            expected = [(m.log_time, c.topic, m.data) for _, c, m in make_reader(f).iter_messages(topics=list(topics))]
        log = reader.RouteLog(path)
        with open(path, "rb") as f:
            assert list(reader._messages(f, topics, log._index)) == expected
            assert list(reader._messages(f, topics, None)) == expected  # mcap's reader, as without an index
        frames = [(f.log_time_ns, f.camera_jpeg, f.range_cm) for f in log.frames() if f.camera_jpeg is not None]
        sensors = list(log.sensor_frames())
        assert len(sensors) == len(frames) > 0
        assert all(a[0] == b[0] and a[1] == b[1] and np.array_equal(a[2], b[2]) for a, b in zip(sensors, frames))


def test_the_shard_writer_makes_row_groups_of_fixed_size_whatever_the_batches(tmp_path):
    import pyarrow as pa

    from promptdrive.datasets.format import SCHEMA, ShardWriter

    def rows(lo, hi):
        return [{"sample_id": f"r/{i}", "task": 1, "route": i} for i in range(lo, hi)]

    w = ShardWriter(tmp_path, "train", row_group_rows=100)
    w.add_batch(pa.Table.from_pylist(rows(0, 7), schema=SCHEMA))
    for row in rows(7, 9):  # rows one by one, between batches, keep their place
        w.add(row)
    w.add_batch(pa.Table.from_pylist(rows(9, 250), schema=SCHEMA).to_batches()[0])
    [shard] = w.close()
    f = pq.ParquetFile(tmp_path / shard["path"])
    assert [f.metadata.row_group(i).num_rows for i in range(f.num_row_groups)] == [100, 100, 50] == \
        [100, 100, shard["rows"] - 200]
    assert f.read(columns=["route"]).column("route").to_pylist() == list(range(250))


# --- resuming ------------------------------------------------------------------------------------------------------
def sha256s(corpus):
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in shards(corpus)}


@pytest.fixture(scope="module")
def many_logs(run, tmp_path_factory):
    """A run of 24 logs (the two real ones, then copies under other names): long enough to be killed mid-way."""
    out = tmp_path_factory.mktemp("many") / "run"
    shutil.copytree(run, out)
    for i in range(2, 24):
        shutil.copy(run / "routes" / f"route-{i % 2:05d}.mcap", out / "routes" / f"route-{i:05d}.mcap")
    return out


@pytest.fixture(scope="module")
def many_logs_corpus(many_logs):
    clean = many_logs.parent / "clean"
    assert main([str(many_logs), "--out", str(clean), "--quiet", "--workers", "1"]) == 0
    return clean


def test_a_killed_build_resumes_and_gives_the_same_shards(many_logs, many_logs_corpus, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "corpus"
    parts = tmp_path / "corpus.partial" / "parts"
    argv = [sys.executable, "-P", "-m", "promptdrive.descriptor.pd_describe", str(many_logs), "--out", str(out),
            "--workers", "2"]
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list(parts.glob("*.json"))) < 3 and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(child.pid, signal.SIGKILL)  # the parent only: its workers see their pipe close and stop
    child.wait()
    done = len(list(parts.glob("*.json")))
    assert not out.exists() and 3 <= done < 24, f"killed too late or too early ({done} parts)"
    again = subprocess.run(argv, capture_output=True, text=True, timeout=300, check=False)
    assert again.returncode == 0, again.stderr
    reused = int(again.stdout.split("reused ")[1].split(" ")[0])
    assert done <= reused < 24  # parts finished after the count and before the kill are reused too
    assert sha256s(out) == sha256s(many_logs_corpus)
    assert not (tmp_path / "corpus.partial").exists()


def test_ctrl_c_keeps_the_finished_logs_and_says_how_to_resume(many_logs, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "corpus"
    parts = tmp_path / "corpus.partial" / "parts"
    child = subprocess.Popen([sys.executable, "-P", "-m", "promptdrive.descriptor.pd_describe", str(many_logs),
                              "--out", str(out), "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True,
                             # Ctrl-C as a terminal delivers it, even when this suite runs with SIGINT ignored
                             # (a shell's background job): an ignored SIGINT is inherited and Python keeps it.
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while len(list(parts.glob("*.json"))) < 3 and child.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.killpg(child.pid, signal.SIGINT)  # as Ctrl-C: the whole process group
    _, err = child.communicate(timeout=60)
    assert child.returncode == 130, err
    assert "interrupted; the logs described so far are kept in" in err and "Traceback" not in err
    assert not out.exists() and len(list(parts.glob("*.json"))) >= 3
    assert not (tmp_path / "corpus.partial" / "corpus").exists()


def test_resume_rebuilds_parts_that_no_longer_match(many_logs, many_logs_corpus, tmp_path, capsys):
    """Parts of other templates, of a log whose bytes changed, a stale temporary and a half-assembled corpus:
    rebuilt or removed; the rest reused."""
    from promptdrive.descriptor.describe import Sampling, describe_log, part_key, work_dir
    from promptdrive.descriptor.render import Renderer

    run = tmp_path / "run"
    shutil.copytree(many_logs, run)
    broken = run / "routes" / "route-00005.mcap"
    broken.write_bytes(broken.read_bytes()[:5000])
    out = tmp_path / "corpus"
    parts = work_dir(out) / "parts"
    parts.mkdir(parents=True)
    key = part_key(Renderer(), ())
    logs = sorted((run / "routes").glob("*.mcap"))
    for log in logs[:8]:  # an interrupted build got this far
        describe_log((log, parts / f"{log.stem}.arrow", key, None, (), Sampling()))
    stale = {**key, "template_hash": "0" * 64}  # made with other templates
    describe_log((logs[6], parts / f"{logs[6].stem}.arrow", stale, None, (), Sampling()))
    shutil.copy(logs[0], logs[3])  # route-00003 now holds other bytes than its part was made from
    (parts / "route-00009.arrow.tmp-12345").write_bytes(b"cut")
    (work_dir(out) / "corpus" / "data").mkdir(parents=True)
    (work_dir(out) / "corpus" / "data" / "train-00000.parquet.tmp-12345").write_bytes(b"cut")

    assert main([str(run), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    captured = capsys.readouterr()
    assert "reused 6 logs of an interrupted build" in captured.out  # 0-2, 4, 5 (skipped again), 7
    assert "skipped" in captured.err and "route-00005.mcap" in captured.err
    assert not work_dir(out).exists()
    clean = tmp_path / "clean"
    assert main([str(run), "--out", str(clean), "--quiet", "--workers", "2"]) == 0
    assert sha256s(out) == sha256s(clean)
    assert (out / "info.json").read_text().replace(str(out), "") == (clean / "info.json").read_text().replace(
        str(clean), "")


def test_a_second_build_of_the_same_corpus_is_refused(run, tmp_path, capsys):
    import fcntl

    from promptdrive.descriptor.describe import work_dir

    out = tmp_path / "corpus"
    work_dir(out).mkdir()
    with open(work_dir(out) / "lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        assert main([str(run), "--out", str(out), "--quiet"]) == 2
    assert "another pd-describe is building it" in capsys.readouterr().err
    assert not out.exists()


def test_every_row_joins_back_to_its_mcap_message(corpus, run):
    from mcap.reader import make_reader

    from promptdrive.collector.logformat import TOPIC_EGO

    table = pq.read_table(shards(corpus)[0], columns=["log", "log_time_ns", "speed", "frame"])
    info = open_corpus(corpus)
    checked = 0
    for log in sorted(set(table.column("log").to_pylist())):
        with open(Path(info.source_run) / log, "rb") as f:
            ego = {m.log_time: json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_EGO])}
        for row in table.filter(pc.equal(table.column("log"), log)).to_pylist():
            assert ego[row["log_time_ns"]]["speed"] == pytest.approx(row["speed"], abs=1e-4)
            checked += 1
    assert checked == table.num_rows > 50
