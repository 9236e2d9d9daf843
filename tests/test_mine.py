"""pd-mine on a real corpus: a perfect driver has no errors, a constant one errs almost everywhere, a real (tiny)
checkpoint mines every frame of the split, an interrupted run resumes to the same rows, the rule's share mode."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch", reason="mining needs torch: pip install 'promptdrive[train]'")

from promptdrive.collector.collect import collect  # noqa: E402
from promptdrive.collector.config import CollectConfig  # noqa: E402
from promptdrive.descriptor.describe import describe_run  # noqa: E402
from promptdrive.datasets.mined import ErrorRule, read_mined  # noqa: E402
from promptdrive.evaluator.mine import mine  # noqa: E402
from promptdrive.evaluator.pd_mine import main as pd_mine  # noqa: E402
from promptdrive.trainer.pd_train import main as pd_train  # noqa: E402


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("mine")
    collect(CollectConfig(routes=2, towns=["grid-small-v1"], route_length=100.0, seed=6), root / "run", 2, quiet=True)
    describe_run(root / "run", root / "corpus", quiet=True)
    return root / "corpus"


def perfect(batch):
    """The expert's own labels as the driver's outputs."""
    return {"waypoints": batch["waypoints"].numpy(), "controls": batch["controls"].numpy(),
            "uncertainty": np.zeros(len(batch["speed"]), dtype=np.float32)}


def constant(batch):
    """A driver that always stands still and brakes."""
    n = len(batch["speed"])
    return {"waypoints": np.zeros((n, 4, 2), dtype=np.float32), "controls": np.tile([0.0, 0.0, 1.0], (n, 1)),
            "uncertainty": np.ones(n, dtype=np.float32)}


def test_a_perfect_driver_has_no_error_frames(corpus, tmp_path):
    meta = mine(corpus, tmp_path / "m", perfect, quiet=True)
    _, table = read_mined(tmp_path / "m")
    assert table.num_rows == meta["rows"] > 50
    error, fired = ErrorRule().flag(table)
    assert not error.any() and set(fired) == {""}
    assert np.allclose(table.column("waypoint_l1").to_numpy(), 0.0)


def test_a_constant_driver_errs_wherever_the_expert_moves(corpus, tmp_path):
    mine(corpus, tmp_path / "m", constant, quiet=True)
    _, table = read_mined(tmp_path / "m")
    error, fired = ErrorRule().flag(table)
    assert error.mean() > 0.6
    # The frames it gets right are the expert's own stands: braking, going nowhere within 2 s.
    right = ~error
    assert (table.column("waypoint_l2_2.0s").to_numpy()[right] <= 1.0).all()
    assert (table.column("d_brake").to_numpy()[right] <= 0.2).all()
    assert all(f and set(f.split(",")) <= {"pedal", "steer", "waypoint"} for f, e in zip(fired, error) if e)
    share, _ = ErrorRule(target_share=0.25).flag(table)
    assert share.sum() == round(0.25 * table.num_rows)


def mined_whole_and_killed(corpus, tmp_path, monkeypatch):
    """An uninterrupted mining (parts of 2 batches of 4) and one killed after 5 batches: (whole, killed) folders."""
    import promptdrive.evaluator.mine as m

    monkeypatch.setattr(m, "PART_BATCHES", 2)
    whole = tmp_path / "whole"
    mine(corpus, whole, constant, batch_size=4, quiet=True)
    calls = {"n": 0}

    def dies_after_five(batch):
        calls["n"] += 1
        if calls["n"] > 5:
            raise KeyboardInterrupt
        return constant(batch)

    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        mine(corpus, out, dies_after_five, batch_size=4, quiet=True)
    return whole, out


def test_an_interrupted_mining_resumes_to_the_same_rows(corpus, tmp_path, monkeypatch):
    whole, out = mined_whole_and_killed(corpus, tmp_path, monkeypatch)
    assert len(list((out / "parts").glob("part-*.parquet"))) == 2  # two parts of two batches were kept
    mine(corpus, out, constant, batch_size=4, quiet=True)
    assert pq.read_table(out / "mined.parquet").equals(pq.read_table(whole / "mined.parquet"))
    assert not (out / "parts").exists()


@pytest.mark.parametrize("damage", ["first part deleted", "last part cut"])
def test_a_missing_or_cut_part_is_mined_again_not_dropped(corpus, tmp_path, monkeypatch, capsys, damage):
    whole, out = mined_whole_and_killed(corpus, tmp_path, monkeypatch)
    first, last = sorted((out / "parts").glob("part-*.parquet"))
    if damage == "first part deleted":
        first.unlink()
    else:
        last.write_bytes(last.read_bytes()[:100])
    capsys.readouterr()
    mine(corpus, out, constant, batch_size=4)
    assert "is missing or unreadable; it and what follows are mined again" in capsys.readouterr().err
    assert pq.read_table(out / "mined.parquet").equals(pq.read_table(whole / "mined.parquet"))


def test_pd_mine_runs_a_real_checkpoint_and_refuses_bad_input(corpus, tmp_path, capsys):
    assert pd_train(["driver", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "3", "--quiet",
                     "--workers", "0"]) == 0
    assert pd_mine(["--data", str(corpus), "--ckpt", str(tmp_path / "ck"), "--out", str(tmp_path / "m"),
                    "--quiet"]) == 0
    meta = json.loads((tmp_path / "m" / "mined.json").read_text())
    info = json.loads((corpus / "info.json").read_text())
    assert meta["rows"] == info["counts"]["train"] and len(meta["checkpoint_sha256"]) == 64
    table = pq.read_table(tmp_path / "m" / "mined.parquet")
    u = table.column("uncertainty").to_numpy()
    assert ((0 < u) & (u < 1)).all() and len(set(table.column("sample_id").to_pylist())) == table.num_rows
    capsys.readouterr()
    assert pd_mine(["--data", str(corpus), "--ckpt", str(tmp_path / "ck"), "--out", str(tmp_path / "x"),
                    "--split", "dev"]) == 2
    assert "--split 'dev'" in capsys.readouterr().err
    assert pd_mine(["--data", str(tmp_path / "nowhere"), "--ckpt", str(tmp_path / "ck"), "--out",
                    str(tmp_path / "y")]) == 2
    assert pd_mine(["--data", str(corpus), "--ckpt", str(tmp_path / "ck"), "--out", str(corpus)]) == 2  # the input
    capsys.readouterr()
    for flags in (["--data", str(corpus)], ["--closed-loop", "--bench", "smoke"]):  # never inside the checkpoint
        assert pd_mine([*flags, "--ckpt", str(tmp_path / "ck"), "--out", str(tmp_path / "ck" / "mined")]) == 2
        assert "lies inside the checkpoint (--ckpt)" in capsys.readouterr().err
        assert not (tmp_path / "ck" / "mined").exists()


def test_parts_of_other_settings_are_not_resumed_and_a_users_parts_folder_is_refused(corpus, tmp_path, monkeypatch):
    import promptdrive.evaluator.mine as m
    from promptdrive.common.outputs import OutputRefused

    monkeypatch.setattr(m, "PART_BATCHES", 2)
    calls = {"n": 0}

    def dies_after_five(batch):
        calls["n"] += 1
        if calls["n"] > 5:
            raise KeyboardInterrupt
        return constant(batch)

    out = tmp_path / "m"
    with pytest.raises(KeyboardInterrupt):
        mine(corpus, out, dies_after_five, batch_size=4, quiet=True)
    mine(corpus, out, perfect, batch_size=8, quiet=True)  # another batch size: the parts are mined anew
    error, _ = ErrorRule().flag(read_mined(out)[1])
    assert not error.any()  # every row is the perfect driver's, none the constant one's
    user = tmp_path / "mine-of-a-user"
    (user / "parts").mkdir(parents=True)
    (user / "parts" / "notes.txt").write_text("keep me")
    with pytest.raises(OutputRefused):
        mine(corpus, user, perfect, quiet=True)
    assert (user / "parts" / "notes.txt").read_text() == "keep me"


def test_a_mined_folder_is_read_through_its_schema(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from promptdrive.common.errors import PromptDriveError
    from promptdrive.datasets.mined import INFO_KEYS, MINED_FILE, MINED_SCHEMA, mined_rows, read_mined, write_mined

    n = 3
    wp = np.zeros((n, 4, 2), np.float32)
    ctl = np.tile(np.float32([0.1, 0.5, 0.0]), (n, 1))
    table = mined_rows([f"r/00000/{k:05d}" for k in range(n)], wp, ctl, np.zeros((n, 3), np.float32),
                       np.zeros(n), wp, np.zeros((n, 3), np.float32))
    assert table.schema == MINED_SCHEMA
    assert table.column("pid_disagreement").to_pylist() == pytest.approx([0.6] * n)
    info = {k: None for k in INFO_KEYS if k not in ("format", "version", "rows")} | {"split": "train"}
    with pytest.raises(ValueError, match="of kind 'guess', expected one of offline, closed-loop"):
        write_mined(tmp_path, table, info | {"kind": "guess"})
    with pytest.raises(ValueError, match="without checkpoint_sha256"):
        write_mined(tmp_path, table, {k: v for k, v in info.items() if k != "checkpoint_sha256"} | {"kind": "offline"})
    write_mined(tmp_path, table, info | {"kind": "offline"})
    info, back = read_mined(tmp_path)
    assert back.equals(table) and info["rows"] == n and set(INFO_KEYS) <= set(info)
    # Rows cut, or one value changed: refused against what mined.json records.
    pq.write_table(table.slice(0, 2), tmp_path / MINED_FILE)
    with pytest.raises(PromptDriveError, match="holds 2 rows, mined.json records 3"):
        read_mined(tmp_path)
    changed = table.set_column(table.schema.get_field_index("uncertainty"), "uncertainty",
                               pa.array([0.0, 0.0, 0.5], pa.float32()))
    pq.write_table(changed, tmp_path / MINED_FILE)
    with pytest.raises(PromptDriveError, match="sha256 differs from mined.json's"):
        read_mined(tmp_path)
    pq.write_table(table.drop(["d_brake"]).append_column("d_brake", pa.array(["x"] * n)), tmp_path / MINED_FILE)
    with pytest.raises(PromptDriveError, match=r"mined.parquet: not of the mined format \(column d_brake \(string"):
        read_mined(tmp_path)
    pq.write_table(table.drop(["uncertainty"]), tmp_path / MINED_FILE)
    with pytest.raises(PromptDriveError, match="missing column uncertainty"):
        read_mined(tmp_path)


def test_a_damaged_shard_is_refused_by_mining_and_by_offline_metrics(corpus, tmp_path, tiny_driver):
    """pd-mine once mined a corpus with 2 flipped bits without a word (8 of 208 rows differed) and recorded the
    clean corpus's hash; pd-eval offline did not check either (issue 24)."""
    import shutil

    from promptdrive.common.errors import PromptDriveError
    from promptdrive.evaluator.pd_eval import main as pd_eval

    damaged = tmp_path / "damaged"
    shutil.copytree(corpus, damaged)
    info = json.loads((damaged / "info.json").read_text())
    shard = damaged / next(s["path"] for s in info["shards"] if s["split"] == "train")
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x04
    shard.write_bytes(bytes(data))
    with pytest.raises(PromptDriveError, match="sha256 differs"):
        mine(damaged, tmp_path / "m", lambda batch: None, quiet=True)
    assert not (tmp_path / "m").exists()
    assert pd_eval(["offline", "--data", str(damaged), "--ckpt", str(tiny_driver), "--split", "train"]) == 2
