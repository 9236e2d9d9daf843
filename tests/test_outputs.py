"""No command deletes or replaces a folder it does not own: every --out is claimed first (common/outputs.py).

Each case snapshots what the user had, runs the real command, and checks exit status 2, the message, and that every
file is still there with the same bytes."""

import hashlib
import json
from pathlib import Path

import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.pd_collect import main as pd_collect
from promptdrive.descriptor.pd_describe import main as pd_describe

torch = pytest.importorskip("torch")
from promptdrive.trainer.pd_train import main as pd_train  # noqa: E402


def snapshot(root: Path) -> dict:
    """Every file under root with its sha256 (and every folder), to compare before and after."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    """A user's folder holding a run, a corpus of it and a folder of their own."""
    root = tmp_path_factory.mktemp("home")
    collect(CollectConfig(routes=1, towns=["grid-small-v1"], route_length=80.0, seed=5, sensors="none"),
            root / "runs" / "x", 1, quiet=True)
    assert pd_describe([str(root / "runs" / "x"), "--out", str(root / "corpora" / "x"), "--quiet",
                        "--workers", "1"]) == 0
    mine = root / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("\\section{Driving}\n")
    (mine / "notes.txt").write_text("keep me\n")
    return root


def refused(capsys, needle: str, run, root: Path) -> str:
    before = snapshot(root)
    capsys.readouterr()
    assert run() == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert "Traceback" not in err
    assert snapshot(root) == before
    return err


@pytest.mark.parametrize("out, needle", [
    ("runs/x", "is the run being described"),
    ("runs", "holds the run being described"),
    (".", "holds the run being described"),
    ("runs/x/corpus", "lies inside the run being described"),
    ("runs/x/routes", "lies inside the run being described"),
    ("thesis", "exists and is not a PromptDrive corpus"),
    ("thesis/chapter1.tex", "is a file, expected a folder"),
])
def test_describe_refuses_an_out_it_does_not_own(home, capsys, monkeypatch, out, needle):
    monkeypatch.chdir(home)
    refused(capsys, needle, lambda: pd_describe(["runs/x", "--out", out, "--quiet", "--workers", "1"]), home)


def test_describe_out_dot_in_a_folder_of_the_users_is_refused(home, capsys, monkeypatch):
    monkeypatch.chdir(home / "thesis")
    refused(capsys, "--out .: exists and is not a PromptDrive corpus",
            lambda: pd_describe([str(home / "runs" / "x"), "--out", ".", "--quiet", "--workers", "1"]), home)


def test_describe_refuses_a_work_folder_that_is_not_its_own(home, capsys, tmp_path):
    (tmp_path / "c.partial").mkdir()
    (tmp_path / "c.partial" / "results.csv").write_text("1,2\n")
    before = snapshot(tmp_path)
    assert pd_describe([str(home / "runs" / "x"), "--out", str(tmp_path / "c"), "--quiet", "--workers", "1"]) == 2
    assert "c.partial: exists and is not a PromptDrive describe work folder" in capsys.readouterr().err
    assert snapshot(tmp_path) == before


def test_describe_replaces_a_corpus_and_writes_an_empty_folder(home, tmp_path):
    corpus = home / "corpora" / "x"
    info = json.loads((corpus / "info.json").read_text())
    assert info["format"] == "promptdrive-corpus"
    before = snapshot(corpus)
    assert pd_describe([str(home / "runs" / "x"), "--out", str(corpus), "--quiet", "--workers", "1"]) == 0
    assert snapshot(corpus) == before  # replaced by the same bytes
    (tmp_path / "empty").mkdir()
    assert pd_describe([str(home / "runs" / "x"), "--out", str(tmp_path / "empty"), "--quiet", "--workers", "1"]) == 0
    assert (tmp_path / "empty" / "info.json").is_file()


def test_a_corpus_written_before_the_format_key_is_still_recognised(home, tmp_path):
    from promptdrive.datasets.format import is_corpus

    old = tmp_path / "old"
    old.mkdir()
    info = json.loads((home / "corpora" / "x" / "info.json").read_text())
    info.pop("format")
    (old / "info.json").write_text(json.dumps(info))
    assert is_corpus(old)
    (old / "info.json").write_text(json.dumps(dict(info, format="something-else")))
    assert not is_corpus(old)
    (old / "info.json").write_text("[1, 2]")
    assert not is_corpus(old)


@pytest.mark.parametrize("out, needle", [
    ("thesis", "exists and is not a PromptDrive run"),
    ("corpora/x", "exists and is not a PromptDrive run"),
    ("thesis/notes.txt", "is a file, expected a folder"),
])
def test_collect_refuses_an_out_it_does_not_own(home, capsys, monkeypatch, out, needle):
    monkeypatch.chdir(home)
    refused(capsys, needle, lambda: pd_collect(["--routes", "1", "--route-length", "80", "--sensors", "none",
                                                "--quiet", "--out", out]), home)


@pytest.mark.parametrize("out, needle", [
    ("corpora/x", "is the corpus (--data)"),
    ("corpora/x/data", "lies inside the corpus (--data)"),
    ("corpora", "holds the corpus (--data)"),
    ("thesis", "exists and is not a PromptDrive training run"),
    ("runs/x", "exists and is not a PromptDrive training run"),
])
def test_train_refuses_an_out_it_does_not_own(home, capsys, monkeypatch, out, needle):
    monkeypatch.chdir(home)
    refused(capsys, needle, lambda: pd_train(["driver", "--data", "corpora/x", "--out", out, "--steps", "1",
                                              "--quiet", "--workers", "0"]), home)
