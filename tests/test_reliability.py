"""The fault matrix of docs/reliability.md: damaged files are not trusted, hostile templates end in exit 2, bad
flags get a message instead of a traceback, killed runs leave no litter. Real runs, real files, real commands."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.pd_collect import main as pd_collect
from promptdrive.descriptor.pd_describe import main as pd_describe
from promptdrive.descriptor.render import Renderer

torch = pytest.importorskip("torch")
from promptdrive.trainer.pd_train import main as pd_train  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "run"
    collect(CollectConfig(routes=2, towns=["grid-small-v1"], route_length=80.0, seed=9), out, 2, quiet=True)
    return out


@pytest.fixture(scope="module")
def corpus(run):
    out = run.parent / "corpus"
    assert pd_describe([str(run), "--out", str(out), "--quiet", "--workers", "1"]) == 0
    return out


def copy_tree(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# --- 3. integrity on the way to training ---------------------------------------------------------------------------
def test_flipped_bytes_in_a_log_chunk_are_reported_not_described(run, tmp_path, capsys):
    bad = copy_tree(run, tmp_path / "run")
    log = bad / "routes" / "route-00000.mcap"
    data = bytearray(log.read_bytes())
    middle = len(data) // 2  # inside a chunk of camera and range image bytes
    data[middle:middle + 64] = bytes(b ^ 0x5A for b in data[middle:middle + 64])
    log.write_bytes(bytes(data))
    assert pd_describe([str(bad), "--out", str(tmp_path / "c"), "--quiet", "--workers", "1"]) == 0
    err = capsys.readouterr().err
    assert "skipped" in err and "route-00000.mcap" in err and ("CRC" in err or "unreadable" in err), err
    info = json.loads((tmp_path / "c" / "info.json").read_text())
    assert [Path(s["path"]).name for s in info["skipped_logs"]] == ["route-00000.mcap"]


@pytest.mark.parametrize("fault, needle", [
    ("flip", "sha256 differs from info.json's"),
    ("swap", "bytes, info.json lists"),
    ("missing", "shard listed in info.json is missing"),
])
def test_a_damaged_or_replaced_shard_is_refused_before_training(corpus, tmp_path, capsys, fault, needle):
    data = copy_tree(corpus, tmp_path / "corpus")
    info = json.loads((data / "info.json").read_text())
    train = data / next(s["path"] for s in info["shards"] if s["split"] == "train")
    if fault == "flip":
        raw = bytearray(train.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        train.write_bytes(bytes(raw))
    elif fault == "swap":
        other = next((s for s in info["shards"] if s["split"] != "train"), None)
        train.write_bytes((data / other["path"]).read_bytes() if other else train.read_bytes()[:-10])
    else:
        train.unlink()
    capsys.readouterr()
    assert pd_train(["driver", "--data", str(data), "--out", str(tmp_path / "ck"), "--steps", "1", "--quiet",
                     "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err


def test_no_verify_shards_skips_the_hashes_and_says_so(corpus, tmp_path, capsys):
    assert pd_train(["driver", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "1",
                     "--workers", "0", "--no-verify-shards"]) == 0
    assert "sha256 are not checked" in capsys.readouterr().err


@pytest.mark.parametrize("fault, needle", [
    ("garbage", "sha256 differs from the one in state.json"),
    ("pickle", "sha256 differs from the one in state.json"),
    ("unhashed", "records no sha256 of model.safetensors, optimizer.safetensors"),
])
def test_a_damaged_checkpoint_is_refused_on_load(corpus, tmp_path, capsys, fault, needle):
    out = tmp_path / "ck"
    args = ["driver", "--data", str(corpus), "--out", str(out), "--quiet", "--workers", "0"]
    assert pd_train([*args, "--steps", "2", "--train.checkpoint_every", "1"]) == 0
    step = out / (out / "latest").read_text().strip()
    weights = step / "model.safetensors"
    if fault == "garbage":
        raw = bytearray(weights.read_bytes())
        raw[-4096:] = os.urandom(4096)
        weights.write_bytes(bytes(raw))
    elif fault == "pickle":
        torch.save({"w": torch.zeros(3)}, weights)  # a pickle under the safetensors name
    else:  # one flipped bit in a tensor (the file still loads) and state.json without its hashes
        raw = bytearray(weights.read_bytes())
        raw[-3] ^= 0x10
        weights.write_bytes(bytes(raw))
        state = json.loads((step / "state.json").read_text())
        state.pop("files")
        (step / "state.json").write_text(json.dumps(state))
    capsys.readouterr()
    assert pd_train([*args, "--steps", "3"]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and "nan" not in err, err


def test_an_hf_folder_with_pickled_weights_only_is_refused(corpus, tmp_path, capsys):
    lm = tmp_path / "lm"
    lm.mkdir()
    (lm / "config.json").write_text(json.dumps({"model_type": "gpt2"}))
    torch.save({"w": torch.zeros(2)}, lm / "pytorch_model.bin")
    assert pd_train(["lm", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "1", "--quiet",
                     "--workers", "0", "--lm", str(lm)]) == 2
    err = capsys.readouterr().err
    assert "no *.safetensors weights" in err and "pytorch_model.bin" in err, err


# --- 4. templates are bounded --------------------------------------------------------------------------------------
@pytest.mark.parametrize("body, needle", [
    ("{% for a in range(100000) %}{% for b in range(100000) %}{% endfor %}{% endfor %}", "longer than"),
    ("{{ 9**(9**9) }}", "exponent"),
    ("{{ 'x' * 10**8 }}", "'*' making"),
    ("{{ range(10**9) | list | length }}", "range"),
    ("{% include 'prompt.j2' %}", "{% include %} is not allowed"),
    ("{% extends 'prompt.j2' %}", "{% extends %} is not allowed"),
    ("{{ range }}", "not data"),
    ("{{ codec }}", "not data"),
    ("{% for i in range(5000) %}{{ 'abcdefgh' }}{% endfor %}", "characters (at most"),
])
def test_a_hostile_template_ends_in_exit_2_naming_it(run, tmp_path, capsys, body, needle):
    templates = tmp_path / "templates"
    templates.mkdir()
    for name in ("system", "prompt"):
        (templates / f"{name}.j2").write_text(Renderer().templates[name].source)
    (templates / "target.j2").write_text("{#- id: target  version: 9  variants: 1 -#}" + body)
    started = time.monotonic()
    assert pd_describe([str(run), "--out", str(tmp_path / "c"), "--quiet", "--workers", "1",
                        "--templates", str(templates)]) == 2
    err = capsys.readouterr().err
    assert "target.j2" in err and needle in err and "Traceback" not in err, err
    assert time.monotonic() - started < 60  # bounded, not hung (a generous wall, not a speed assert)
    assert not (tmp_path / "c").exists() and not (tmp_path / "c.partial").exists()  # no litter either


# --- 5. messages instead of tracebacks -----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, needle", [
    (["--seed", "-1"], "--seed must be a non-negative integer"),
    (["--route-length", "5"], "--route-length must be at least 50 m"),
    (["--route-length", "nan"], "--route-length must be at least 50 m"),
])
def test_collect_bad_flags_exit_2_and_write_nothing(tmp_path, capsys, argv, needle):
    assert pd_collect([*argv, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_collect_caps_workers_at_the_cpus(tmp_path, capsys):
    assert pd_collect(["--routes", "1", "--route-length", "80", "--towns", "grid-small-v1", "--sensors", "none",
                       "--workers", "1000", "--quiet", "--out", str(tmp_path / "x")]) == 0
    assert f"--workers 1000 capped at {os.cpu_count()}" in capsys.readouterr().err


def test_an_out_name_too_long_is_refused(run, tmp_path, capsys):
    long = tmp_path / ("c" * 250)
    assert pd_describe([str(run), "--out", str(long), "--quiet"]) == 2
    assert "too long here" in capsys.readouterr().err
    assert pd_collect(["--routes", "1", "--quiet", "--out", str(long)]) == 2
    assert "too long here" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["collect", "describe", "train", "mine", "eval run", "eval report",
                                     "eval table --csv", "eval table --plots", "eval offline --json", "export"])
@pytest.mark.parametrize("where", ["name", "folder"])
def test_every_output_named_past_the_file_systems_limit_is_one_line_and_exit_2(tiny_corpus, tiny_driver, tmp_path,
                                                                               capsys, command, where):
    """300 bytes: past NAME_MAX itself, where every stat() of the path raises (once a traceback, issue 24)."""
    from promptdrive.descriptor.pd_export import main as pd_export
    from promptdrive.evaluator.pd_eval import main as pd_eval
    from promptdrive.evaluator.pd_mine import main as pd_mine

    long = str(tmp_path / ("n" * 300)) if where == "name" else str(tmp_path / ("f" * 300) / "out")
    corpus, ckpt = str(tiny_corpus / "corpus"), str(tiny_driver)
    evaluation = tmp_path / "evaluation"
    if command.startswith("eval ") and command != "eval run" and command != "eval offline --json":
        assert pd_eval(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "1", "--limit", "1", "--out",
                        str(evaluation), "--quiet", "--sensors", "none"]) == 0
    runs = {
        "collect": lambda: pd_collect(["--routes", "1", "--quiet", "--out", long]),
        "describe": lambda: pd_describe([str(tiny_corpus / "run"), "--out", long, "--quiet"]),
        "train": lambda: pd_train(["driver", "--data", corpus, "--out", long, "--steps", "1", "--quiet"]),
        "mine": lambda: pd_mine(["--data", corpus, "--ckpt", ckpt, "--out", long, "--quiet"]),
        "eval run": lambda: pd_eval(["run", "--agent", "expert", "--out", long, "--quiet"]),
        "eval report": lambda: pd_eval(["report", str(evaluation), "--out", long]),
        "eval table --csv": lambda: pd_eval(["table", str(evaluation), "--csv", long + ".csv"]),
        "eval table --plots": lambda: pd_eval(["table", str(evaluation), "--plots", long]),
        "eval offline --json": lambda: pd_eval(["offline", "--data", corpus, "--ckpt", ckpt, "--json", long]),
        "export": lambda: pd_export(["chat", corpus, long, "--quiet"]),
    }
    capsys.readouterr()
    assert runs[command]() == 2
    err = capsys.readouterr().err
    assert "too long here" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("setting, needle", [
    (["--train.checkpoint_every", "0"], "--train.checkpoint_every 0: must be at least 1"),
    (["--train.log_every", "0"], "--train.log_every 0: must be at least 1"),
    (["--encoder.c1", "0"], "--encoder.c1 0: must be at least 1"),
    (["--encoder.fusion_heads", "3"], "--encoder.fusion_heads 3: must divide --encoder.fusion_width (64)"),
    (["--train.augment_deg", "1e400"], "--train.augment_deg inf: must be a finite number"),
    (["--batch-size", "0"], "--batch-size 0: must be at least 1"),
])
def test_train_bad_settings_exit_2_before_anything_runs(corpus, tmp_path, capsys, setting, needle):
    assert pd_train(["driver", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "1", "--quiet",
                     "--workers", "0", *setting]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err, err
    assert not (tmp_path / "ck").exists()


def test_sigterm_stops_describe_with_143_and_says_what_is_kept(run, tmp_path):
    many = tmp_path / "run"
    many.mkdir()
    shutil.copytree(run / "routes", many / "routes")
    for k in range(2, 24):  # more logs, so that the build is still running when the signal comes
        for ext in ("mcap", "json"):
            shutil.copy(run / "routes" / f"route-0000{k % 2}.{ext}", many / "routes" / f"route-{k:05d}.{ext}")
    child = subprocess.Popen([sys.executable, "-c", "import sys; from promptdrive.descriptor.pd_describe import "
                              "main; sys.exit(main(sys.argv[1:]))", str(many), "--out", str(tmp_path / "c"),
                              "--workers", "2"], stderr=subprocess.PIPE, text=True)
    parts = tmp_path / "c.partial" / "parts"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not (parts.is_dir() and any(parts.glob("*.json"))):
        time.sleep(0.05)
    child.send_signal(signal.SIGTERM)
    _, err = child.communicate(timeout=120)
    assert child.returncode == 143, err
    assert "interrupted" in err and "c.partial" in err and "Traceback" not in err, err


# --- 7. litter -----------------------------------------------------------------------------------------------------
def test_a_killed_trainings_temporaries_are_removed_on_the_next_run(corpus, tmp_path, capsys):
    out = tmp_path / "ck"
    args = ["driver", "--data", str(corpus), "--out", str(out), "--workers", "0"]
    assert pd_train([*args, "--steps", "1", "--quiet"]) == 0
    dead = 2**22 + 12345  # no such process
    (out / f".step-000002.tmp-{dead}").mkdir()
    (out / f".step-000002.tmp-{dead}" / "model.safetensors").write_bytes(b"half")
    (out / f".latest.tmp-{dead}").write_text("step-000002\n")
    mine = out / f".step-000009.tmp-{os.getpid()}"  # a live process's: left alone
    mine.mkdir()
    capsys.readouterr()
    assert pd_train([*args, "--steps", "2"]) == 0
    err = capsys.readouterr().err
    assert f".step-000002.tmp-{dead}" in err and "left by a run that was killed" in err
    assert not (out / f".step-000002.tmp-{dead}").exists() and not (out / f".latest.tmp-{dead}").exists()
    assert mine.exists()


def test_a_batch_that_cannot_fit_is_refused_with_the_estimate(corpus, tmp_path, capsys):
    assert pd_train(["driver", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "1", "--quiet",
                     "--workers", "0", "--batch-size", "10000000"]) == 2
    err = capsys.readouterr().err
    assert "--batch-size 10000000: needs about" in err and "GiB available" in err and "rows fit" in err, err
    assert not list((tmp_path / "ck").glob("step-*"))  # refused before the first step


@contextmanager
def small_disk(tmp_path: Path, size: str):
    """A tmpfs of `size` mounted at tmp_path/disk for the block (skips the test where mounting needs root)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(disk)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        yield disk
    finally:
        subprocess.run(["umount", str(disk)], capture_output=True)


def test_a_full_disk_stops_collection_with_a_message_and_no_partial_log(tmp_path, capsys):
    with small_disk(tmp_path, "3m") as disk:
        assert pd_collect(["--routes", "6", "--route-length", "250", "--towns", "grid-v1", "--workers", "1",
                           "--quiet", "--out", str(disk / "run")]) == 2
        err = capsys.readouterr().err
        assert "the disk is full" in err and "rerun the same command" in err and "Traceback" not in err, err
        routes = disk / "run" / "routes"
        assert not list(routes.glob("*.tmp-*"))  # no partial log or row
        from promptdrive.collector.reader import RouteLog

        for log in routes.glob("*.mcap"):  # every log there is whole
            assert RouteLog(log).summary is not None


def test_pool_workers_ignore_ctrl_c_from_their_first_instruction():
    """Ctrl-C reaches the whole process group: a worker still importing must not print a KeyboardInterrupt
    traceback, so SIGINT is ignored before the worker's interpreter starts, and the parent's handler is restored."""
    from promptdrive.common.errors import worker_pool

    before = signal.getsignal(signal.SIGINT)
    pool = worker_pool(1)
    try:
        assert pool.apply(signal.getsignal, (signal.SIGINT,)) == signal.SIG_IGN
    finally:
        pool.terminate()
    assert signal.getsignal(signal.SIGINT) is before


def test_a_full_disk_stops_an_evaluation_instead_of_scoring_crashed_routes(tmp_path, capsys):
    """Routes once failed as "Simulation crashed" from ENOSPC: DS 33.3 instead of 100, eligible, exit 0."""
    from promptdrive.evaluator.pd_eval import main as pd_eval

    with small_disk(tmp_path, "2m") as disk:
        assert pd_eval(["run", "--agent", "expert", "--bench", "smoke", "--seeds", "1", "--quiet",
                        "--out", str(disk / "eval")]) == 2
        err = capsys.readouterr().err
        assert "the disk is full" in err and "rerun the same command" in err and "Traceback" not in err, err
        assert not list((disk / "eval" / "logs").glob("*.tmp-*"))
        results = disk / "eval" / "results.json"
        if results.is_file():  # what it holds are routes that ran whole, none scored from the full disk
            records = json.loads(results.read_text())["_checkpoint"]["records"]
            assert all("Simulation crashed" not in r["status"] for r in records)


@pytest.mark.parametrize("command, size", [("describe", "64k"), ("export", "64k"), ("train", "64k"), ("mine", "8k")])
def test_a_full_disk_stops_every_writing_command_with_one_line(tiny_corpus, tiny_driver, tmp_path, capsys, command,
                                                               size):
    """pd-describe, pd-export, pd-train and pd-mine once ended with an OSError traceback on a full disk."""
    from promptdrive.descriptor.pd_export import main as pd_export
    from promptdrive.evaluator.pd_mine import main as pd_mine

    corpus = str(tiny_corpus / "corpus")
    with small_disk(tmp_path, size) as disk:
        out = str(disk / "out")
        if command == "describe":
            status = pd_describe([str(tiny_corpus / "run"), "--out", out, "--quiet", "--workers", "1"])
        elif command == "export":
            status = pd_export(["llava", corpus, out, "--quiet"])
        elif command == "train":
            status = pd_train(["driver", "--data", corpus, "--out", out, "--steps", "2", "--quiet", "--workers", "0"])
        else:
            status = pd_mine(["--data", corpus, "--ckpt", str(tiny_driver), "--out", out, "--quiet"])
        err = capsys.readouterr().err
        assert status == 2 and "the disk is full" in err and "rerun the same command" in err, err
        assert "Traceback" not in err
        assert not [p for p in disk.rglob("*") if ".tmp-" in p.name]  # nothing half written is left
