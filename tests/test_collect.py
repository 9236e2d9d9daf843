"""pd-collect as a user runs it: bad input, determinism across worker counts, resuming after a kill."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from promptdrive.collector.pd_collect import main

ARGS = ["--routes", "3", "--towns", "grid-small-v1,grid-stop-v1", "--route-length", "120", "--seed", "3", "--quiet"]


def messages(run: Path) -> dict[str, list]:
    out = {}
    for log in sorted((run / "routes").glob("*.mcap")):
        with open(log, "rb") as f:
            out[log.name] = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main([*ARGS, "--out", str(out), "--workers", "2"]) == 0
    return out


@pytest.mark.parametrize("argv, needle", [
    (["--routes", "0"], "--routes must be a positive"),
    (["--sim", "carla"], "--sim 'carla' is unknown"),
    (["--towns", "atlantis-v1"], "unknown town 'atlantis-v1'"),
    (["--towns", "merge-v1"], "'merge-v1' is a highway town"),
    (["--record-hz", "3"], "--record-hz must divide"),
    (["--density", "rush"], "--density 'rush' is unknown"),
    (["--workers", "0"], "--workers must be at least 1"),
    (["--engine", "spark"], "--engine 'spark' is unknown: expected one of pool, ray"),
    (["--ray-address", "auto"], "--ray-address 'auto' needs --engine ray"),
])
def test_bad_input_is_refused_with_exit_status_2(argv, needle, tmp_path, capsys):
    assert main([*argv, "--out", str(tmp_path / "x")]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()  # nothing written


def test_the_ray_engine_without_ray_installed_says_how_to_install_it(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails, as where it is not installed
    assert main(["--engine", "ray", "--out", str(tmp_path / "x")]) == 2
    assert 'pip install "promptdrive[ray]"' in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_an_output_folder_of_another_run_is_refused_and_kept(reference, capsys):
    before = {p: p.stat().st_mtime_ns for p in reference.rglob("*")}
    assert main([*ARGS[:-3], "--seed", "4", "--quiet", "--out", str(reference)]) == 2
    err = capsys.readouterr().err
    assert "holds another run" in err and "seed: 3 there, 4 here" in err
    assert {p: p.stat().st_mtime_ns for p in reference.rglob("*")} == before


def test_same_seed_gives_the_same_logs_whatever_the_workers(reference, tmp_path):
    assert main([*ARGS, "--out", str(tmp_path / "one"), "--workers", "1"]) == 0
    a, b = messages(reference), messages(tmp_path / "one")
    assert list(a) == ["route-00000.mcap", "route-00001.mcap", "route-00002.mcap"]
    assert a == b


def test_a_killed_collection_resumes_to_the_same_logs(reference, tmp_path):
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "promptdrive.collector.pd_collect", *ARGS, "--out", str(out), "--workers", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / "routes" / "route-00000.json").exists() and time.time() < deadline:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)  # no chance to clean up
    proc.wait()
    done_before = sorted(p.name for p in (out / "routes").glob("*.mcap"))
    assert "route-00000.mcap" in done_before and len(done_before) < 3
    assert main([*ARGS, "--out", str(out), "--workers", "1"]) == 0
    assert messages(out) == messages(reference)
    assert not list(out.rglob("*.tmp-*"))
    # A rerun of a finished run does nothing new.
    stamp = (out / "routes" / "route-00000.mcap").stat().st_mtime_ns
    assert main([*ARGS, "--out", str(out), "--workers", "1"]) == 0
    assert (out / "routes" / "route-00000.mcap").stat().st_mtime_ns == stamp


def test_help_documents_every_flag_with_its_default(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--routes", "--out", "--sim", "--towns", "--workers", "--seed", "--route-length", "--record-hz"):
        assert flag in text
    assert "(default: 4)" in text and "(default: sumo)" in text


@pytest.mark.parametrize("damage, needle", [
    ("truncate", "is damaged (1000 bytes"),
    ("flip", "its sha256 differs"),
    ("row_list", "is not a complete index row"),
    ("row_key", "is not a complete index row"),
    ("delete", "is missing"),
])
def test_a_damaged_log_or_row_is_collected_again(reference, tmp_path, capsys, damage, needle):
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(reference, run)
    log, row = run / "routes" / "route-00001.mcap", run / "routes" / "route-00001.json"
    whole = log.read_bytes()
    if damage == "truncate":
        log.write_bytes(whole[:1000])
    elif damage == "flip":
        log.write_bytes(whole[:500] + bytes(b ^ 0xFF for b in whole[500:564]) + whole[564:])
    elif damage == "row_list":
        row.write_text("[]")
    elif damage == "row_key":
        row.write_text(json.dumps({k: v for k, v in json.loads(row.read_text()).items() if k != "log_sha256"}))
    elif damage == "delete":
        log.unlink()
    capsys.readouterr()
    assert main([*ARGS[:-1], "--out", str(run), "--workers", "1"]) == 0
    err = capsys.readouterr().err
    assert "route-00001: " in err and needle in err and "collecting it again" in err, err
    assert "route-00000:" not in err and "route-00002:" not in err  # the whole logs are kept
    assert log.read_bytes() == whole  # collected again, byte for byte
    assert messages(run) == messages(reference)


def test_a_driven_row_a_crashed_one_and_one_read_back_have_one_set_of_columns(reference, tmp_path):
    import json

    import pyarrow.parquet as pq

    from promptdrive.collector.collect import summarise, write_index
    from promptdrive.collector.config import CollectConfig, plan_routes
    from promptdrive.collector.index import RouteRow

    files = sorted((reference / "routes").glob("*.json"))
    rows = [RouteRow.from_columns(json.loads(p.read_text())) for p in files]
    assert [r.columns() for r in rows] == [json.loads(p.read_text()) for p in files]
    spec = plan_routes(CollectConfig(routes=3, towns=["grid-small-v1", "grid-stop-v1"], seed=3))[0]
    crashed = RouteRow.crashed(spec, "RuntimeError: the simulator fell over", 1.5)
    assert list(crashed.columns()) == list(rows[0].columns())
    assert crashed["n_blocked"] == 0 and crashed.get("agent_calls") is None  # read by column, as the evaluator does
    # An index that starts with a crash has the columns, in the order, of one that starts with a driven route.
    write_index(tmp_path, [crashed, *rows[1:]])
    assert pq.read_table(tmp_path / "routes.parquet").column_names == \
        pq.read_table(reference / "routes.parquet").column_names
    summary = summarise([crashed, *rows[1:]])
    assert summary["all"]["routes"] == 3 and summary["all"]["crashed"] == 1 and summary["all"]["ok"] <= 2
    # A crash read back from its row file is still one (collect runs it again).
    assert RouteRow.from_columns(json.loads(json.dumps(crashed.columns()))).simulation_crashed
