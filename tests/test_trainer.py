"""The trainer on a real corpus: a few short SUMO routes collected with all sensors and described, then streamed,
encoded at the paper's sizes, trained tiny for a few steps (driver and LM), checkpointed and resumed."""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch", reason="the trainer needs torch: pip install 'promptdrive[train]'")

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.sensors.codecs import (
    LidarSpec, bev, decode_ranges, encode_ranges, points_from_ranges, range_image,
)
from promptdrive.collector.sensors.lidar import cast
from promptdrive.datasets.format import CORPUS_VERSION, INFO_FILE, CorpusInfo, ShardWriter, open_corpus, verify_shards
from promptdrive.descriptor.codec import NumberCodec
from promptdrive.descriptor.describe import describe_run
from promptdrive.trainer import (
    checkpoint,
    rl,
)
from promptdrive.trainer.data import (
    BEV_SIZE,
    DRIVER_COLUMNS,
    LM_COLUMNS,
    CorpusProblem,
    CorpusStream,
    camera_shift_px,
    make_loader,
    rotation,
)
from promptdrive.trainer.driver import DrivingModel
from promptdrive.trainer.lm import MultiModalLM, TinyCausalLM, train_tokenizer
from promptdrive.trainer.loop import TOKENIZER_FILE, read_metrics
from promptdrive.trainer.pd_train import main
from promptdrive.trainer.presets import PRESETS, SECTIONS, Preset, field_comments, translate_set
from promptdrive.trainer.rl import PARSE_PENALTY, clipped_pg_loss, token_spans


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = tmp_path_factory.mktemp("trainer")
    collect(CollectConfig(routes=3, towns=["grid-small-v1"], route_length=100.0, seed=5), root / "run", 2, quiet=True)
    describe_run(root / "run", root / "corpus", quiet=True)
    return root / "corpus"


def subset(corpus: Path, out: Path, n: int, edit=None, **info_fields) -> Path:
    """A corpus of the first `n` train rows of `corpus` (each passed through `edit`), written by the corpus's own
    writer; its info.json has the source's geometry unless `info_fields` give another."""
    src = open_corpus(corpus)
    shard = next(s for s in src.shards if s["split"] == "train")
    rows = pq.read_table(corpus / shard["path"]).slice(0, n).to_pylist()
    writer = ShardWriter(out, "train")
    for row in rows:
        writer.add(edit(row) if edit else row)
    geometry = {"sensors": src.sensors, "bev_grid": src.bev_grid, "commands": src.commands, **info_fields}
    info = CorpusInfo(counts={"train": n}, task_counts={"1": n}, source_run=src.source_run, shards=writer.close(),
                      **geometry)
    (out / INFO_FILE).write_text(info.to_json())
    return out


def first_batch(corpus: Path, n: int, columns=DRIVER_COLUMNS, lidar_input="pillars") -> dict:
    return next(iter(CorpusStream(corpus, "train", columns, n, infinite=False, workers=0, lidar_input=lidar_input)))


def fit_one_batch(cfg, batch: dict, part: str, steps: int = 30, **weights) -> tuple[DrivingModel, float]:
    """A driving model of `cfg` trained `steps` AdamW steps on one batch (driver_loss with `weights`), and the
    loss part `part` at its first step."""
    from promptdrive.trainer.driver import driver_loss

    torch.manual_seed(0)
    model = DrivingModel(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(steps):
        loss, parts = driver_loss(model(batch), batch, **weights)
        first = parts[part] if first is None else first
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model, first


def test_paper_sizes_every_module_one_forward_pass(corpus):
    cfg = PRESETS["paper"].encoder
    batch = first_batch(corpus, 1, LM_COLUMNS)
    model = DrivingModel(cfg).eval()
    with torch.no_grad():
        maps = model.encoder.feature_maps(batch)
        assert tuple(maps["image"].shape) == (1, 3, 160, 704)
        assert tuple(maps["lidar"].shape) == (1, 33, 256, 256)  # the paper's pillar BEV feature
        assert tuple(maps["image1"].shape) == (1, 72, 40, 176) and tuple(maps["lidar1"].shape) == (1, 72, 64, 64)
        assert tuple(maps["image2"].shape) == (1, 216, 20, 88) and tuple(maps["lidar2"].shape) == (1, 216, 32, 32)
        tokens = model.encoder(batch)
        assert tuple(tokens.shape) == (1, 10 * 44 + 16 * 16, 512)
        out = model(batch)
    assert tuple(out["waypoints"].shape) == (1, 4, 2) and tuple(out["controls"].shape) == (1, 3)
    assert tuple(out["uncertainty_logit"].shape) == (1,)
    assert -1 <= float(out["controls"][0, 0]) <= 1 and 0 <= float(out["controls"][0, 1]) <= 1
    attn = model.encoder.fusion1.attention.layers[0]
    assert attn.self_attn.embed_dim == 512 and attn.self_attn.num_heads == 4
    assert len(model.encoder.fusion1.attention.layers) == 2 and len(model.encoder.encoder.layers) == 4
    tok = train_tokenizer((batch["system"][0] + batch["prompt"][0] + batch["target"][0],), 300)
    lm = MultiModalLM(cfg, TinyCausalLM(PRESETS["paper"].lm, len(tok)), tok).eval()
    with torch.no_grad():
        loss, aux = lm(batch)
    assert aux["ids"].shape[1] > 696 and math.isfinite(float(loss))
    assert int((aux["ids"] == tok.mm_id).sum()) == 696  # every joint token stands in the prompt


def test_bev_input_shapes(corpus):
    cfg = PRESETS["tiny"].encoder.__class__(**{**PRESETS["tiny"].encoder.__dict__, "lidar_input": "bev"})
    batch = first_batch(corpus, 2, lidar_input="bev")
    assert tuple(batch["bev"].shape) == (2, 2, BEV_SIZE, BEV_SIZE) and int(batch["bev"].max()) > 0
    out = DrivingModel(cfg)(batch)
    assert tuple(out["waypoints"].shape) == (2, 4, 2)


def test_stream_splits_units_across_ranks_and_workers_without_overlap(corpus):
    one = [i for b in CorpusStream(corpus, batch_size=7, infinite=False, workers=0) for i in b["sample_id"]]
    assert len(one) == len(set(one)) == CorpusStream(corpus, workers=0).rows()
    parts = []
    for rank in range(2):
        stream = CorpusStream(corpus, batch_size=7, infinite=False, rank=rank, world=2, workers=2)
        assert stream.workers == min(2, len(stream.units) // 2) >= 1  # every worker needs a unit of its own
        parts.append([i for b in make_loader(stream) for i in b["sample_id"]])
    assert not set(parts[0]) & set(parts[1])
    assert sorted(parts[0] + parts[1]) == sorted(one)


def test_stream_resumes_at_a_batch_without_replaying(corpus):
    def ids(start, n):
        loader = make_loader(CorpusStream(corpus, batch_size=4, seed=3, augment_deg=20, start_batch=start, workers=2))
        out = []
        for k, b in zip(range(n), loader):
            out.append((b["sample_id"], b["augment_deg"].tolist()))
        return out

    whole = ids(0, 9)
    assert ids(5, 4) == whole[5:]
    assert len({i for b, _ in whole for i in b}) == 36  # shuffled across units, no row twice in 9 batches


def test_angular_augmentation_rotates_lidar_labels_and_camera_together(corpus):
    plain = {b["sample_id"][0]: b for b in CorpusStream(corpus, batch_size=1, infinite=False, workers=0,
                                                         lidar_input="bev")}
    ranges = {}
    for shard in sorted((corpus / "data").glob("train-*.parquet")):
        t = pq.read_table(shard, columns=["sample_id", "lidar_range_cm"])
        ranges.update(zip(t.column(0).to_pylist(), t.column(1).to_pylist()))
    checked = 0
    for batch in CorpusStream(corpus, batch_size=1, augment_deg=20, seed=1, workers=0, lidar_input="bev"):
        sid, deg = batch["sample_id"][0], float(batch["augment_deg"][0])
        before = plain[sid]
        wp = before["waypoints"][0]
        if abs(deg) < 5 or wp[-1, 0] < 3 or abs(float(wp[-1, 1])) > 0.2:
            continue  # wanted: a clear angle, the ego driving straight on
        rot = torch.from_numpy(rotation(-math.radians(deg)))
        assert torch.allclose(batch["waypoints"][0], wp @ rot.T, atol=1e-5)
        assert torch.allclose(batch["far_target"][0], before["far_target"][0] @ rot.T, atol=1e-4)
        # An ego yawed left sees the road ahead turn to its right (y < 0), and the reverse.
        assert math.copysign(1, float(batch["waypoints"][0, -1, 1])) == -math.copysign(1, deg)
        # The LiDAR turned with the labels: the BEV is the one of the rotated points, built here independently.
        spec = LidarSpec()
        pts = points_from_ranges(spec, decode_ranges(
            np.frombuffer(ranges[sid], "<u2").reshape(spec.beams, spec.azimuths)))
        c, s_ = math.cos(math.radians(deg)), math.sin(math.radians(deg))
        turned = np.stack([c * pts[:, 0] + s_ * pts[:, 1], -s_ * pts[:, 0] + c * pts[:, 1], pts[:, 2]], 1)
        assert np.array_equal(batch["bev"][0].numpy(), bev(turned.astype(np.float32)))
        assert not np.array_equal(batch["bev"][0].numpy(), before["bev"][0].numpy())
        # The camera: the content moves right when the ego yaws left.
        px = camera_shift_px(deg, open_corpus(corpus).sensors["camera"]["cameras"][1]["fx"])
        assert abs(px) >= 10
        a, b = before["image"][0], batch["image"][0]
        if px > 0:
            assert torch.equal(b[..., px:], a[..., :-px]) and int(b[..., :px].max()) == 0
        else:
            assert torch.equal(b[..., :px], a[..., -px:]) and int(b[..., px:].max()) == 0
        checked += 1
        if checked == 3:
            break
    assert checked == 3


# --- the geometry comes from the corpus ----------------------------------------------------------------------------
def test_the_trainer_imports_no_sensor_or_route_constants_of_the_collector():
    """What the rows mean comes from info.json: the trainer takes only the codecs, errors and output folders. The
    object-level planner alone reads its frames' perception records back from the logs (the reader and the
    Perception record the evaluator drives it with)."""
    import ast

    allowed = {"promptdrive.common.errors", "promptdrive.common.outputs", "promptdrive.collector.sensors.codecs"}
    planner_reads = {"promptdrive.collector.reader", "promptdrive.collector.agent"}
    used = set()
    for path in sorted((Path(__file__).resolve().parents[1] / "trainer").glob("*.py")):
        here = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("promptdrive.collector"):
                here.add(node.module)
            elif isinstance(node, ast.Import):
                here |= {a.name for a in node.names if a.name.startswith("promptdrive.collector")}
        used |= here - planner_reads if path.name == "planner.py" else here
    assert "promptdrive.collector.sensors.codecs" in used and used <= allowed, used - allowed


# A LiDAR unlike the collector's: its sweeps are (16, 360) and its mount is lower and further back.
OTHER_LIDAR = LidarSpec(beams=16, azimuths=360, fov_down_deg=-30.0, fov_up_deg=10.0, max_range=40.0, x=0.4, y=0.1,
                        z=1.9)


def test_rows_decode_with_the_lidar_and_commands_info_json_records(corpus, tmp_path):
    """Rows holding sweeps of another LiDAR, with that LiDAR's calibration and another command vocabulary in
    info.json: the stream decodes them by it; the same rows under the collector's calibration are refused."""
    src = open_corpus(corpus)
    ground = encode_ranges(cast(OTHER_LIDAR, None))  # an empty road: every return is on the ground
    sweep = ground.astype("<u2").tobytes()
    commands = {"-1": "void", "1": "left", "2": "right", "3": "straight", "5": "change_lane_left",
                "6": "change_lane_right", "10": "follow_lane"}  # follow_lane last: index 6, not 4
    other = subset(corpus, tmp_path / "other", 8, lambda row: dict(row, lidar_range_cm=sweep),
                   sensors={**src.sensors, "lidar": OTHER_LIDAR.calibration()}, commands=commands)
    spec = LidarSpec.from_calibration(open_corpus(other).sensors["lidar"])
    assert spec == OTHER_LIDAR
    points = points_from_ranges(spec, decode_ranges(range_image(sweep, spec)))
    expected = bev(points)
    # Decoded on its own mount, the sweep lies on the ground: counts below the split, none above it.
    assert expected[0].sum() > 1000 and expected[1].sum() == 0
    batch = first_batch(other, 8, lidar_input="bev")
    assert all(np.array_equal(b, expected) for b in batch["bev"].numpy())
    pillars = first_batch(other, 8)
    assert float(pillars["pillar_features"][:, 2].abs().max()) < 0.01  # z of every point
    names = pq.read_table(corpus / src.shards[0]["path"], columns=["command"]).column(0).to_pylist()[:8]
    index = {"void": 0, "left": 1, "right": 2, "straight": 3, "follow_lane": 6}
    assert batch["command"].tolist() == [index.get(n, 0) for n in names] and "follow_lane" in names
    wrong = subset(corpus, tmp_path / "wrong", 8, lambda row: dict(row, lidar_range_cm=sweep))
    with pytest.raises(CorpusProblem, match=r"range image of 11520 bytes, the LiDAR's 32x720"):
        first_batch(wrong, 8)


def test_a_corpus_of_an_older_minor_without_its_new_columns_still_trains(corpus, tmp_path):
    """A 4.0 corpus has no `instruction` column (4.1 added it) nor `stood_s` (4.2): its rows stream as they did,
    for the driver and the LM; a target-speed head reads the time stood as 0."""
    import hashlib
    import shutil

    from promptdrive.datasets.format import MINOR_COLUMNS

    old = tmp_path / "old"
    shutil.copytree(corpus, old)
    info = json.loads((old / INFO_FILE).read_text())
    for shard in info["shards"]:
        path = old / shard["path"]
        table = pq.read_table(path)
        pq.write_table(table.drop_columns(list(MINOR_COLUMNS)), path)
        shard.update(bytes=path.stat().st_size, sha256=hashlib.sha256(path.read_bytes()).hexdigest())
    (old / INFO_FILE).write_text(json.dumps(dict(info, version="4.0")))
    assert "instruction" not in pq.read_schema(old / info["shards"][0]["path"]).names
    for columns in (DRIVER_COLUMNS, LM_COLUMNS):
        batch = next(iter(CorpusStream(old, "train", columns, 4, 0, 0.0, "pillars", infinite=False, workers=0)))
        assert len(batch["sample_id"]) == 4
    from dataclasses import replace

    from promptdrive.trainer.data import driver_columns

    speed_head = driver_columns(replace(PRESETS["tiny"].encoder, target_speed_head=True))
    batch = next(iter(CorpusStream(old, "train", speed_head, 4, 0, 0.0, "pillars", infinite=False, workers=0)))
    assert batch["stood"].tolist() == [0.0] * 4 and batch["target_speed"].shape == (4,)


def test_a_corpus_without_its_geometry_is_not_trained(corpus, tmp_path):
    import shutil

    old = tmp_path / "old"
    shutil.copytree(corpus, old)
    info = json.loads((old / INFO_FILE).read_text())
    for key in ("sensors", "bev_grid", "commands"):
        del info[key]
    (old / INFO_FILE).write_text(json.dumps(info))
    opened = open_corpus(old)  # the rows are readable, the check of the shards too
    assert opened.sensors is None and verify_shards(old, opened) > 0
    version = re.escape(CORPUS_VERSION)
    with pytest.raises(CorpusProblem, match=rf"corpus format {version} records no sensors or commands in info\.json "
                                            rf"\(format {version} does\); rebuild it .*pd-describe"):
        CorpusStream(old, workers=0)


def test_the_waypoint_horizon_is_read_from_info_json(corpus, tmp_path):
    import shutil

    from promptdrive.trainer.data import require_corpus

    assert open_corpus(corpus).waypoints == {"count": 4, "dt": 0.5}
    other = tmp_path / "other"
    shutil.copytree(corpus, other)
    info = json.loads((other / INFO_FILE).read_text())
    info["waypoints"] = {"count": 4, "dt": 0.25}
    (other / INFO_FILE).write_text(json.dumps(info))
    with pytest.raises(CorpusProblem, match=r"its waypoints are 4 at 0\.25 s \(info\.json\); the models and the "
                                            r"waypoint controller are built for 4 at 0\.5 s"):
        require_corpus(other)


def test_a_checkpoint_records_the_geometry_it_was_trained_on(corpus, tmp_path):
    out = tmp_path / "ck"
    assert main(["driver", "--data", str(corpus), "--out", str(out), "--steps", "1", "--quiet", "--workers", "0"]) == 0
    state = json.loads((checkpoint.latest(out) / "state.json").read_text())
    info = open_corpus(corpus)
    assert state["geometry"] == {"sensors": info.sensors, "bev_grid": info.bev_grid, "commands": info.commands}


def _eval_waypoint_l1(model, batch) -> float:
    model.eval()
    with torch.no_grad():
        out = model(batch)
    return float((out["waypoints"] - batch["waypoints"]).abs().mean())


@pytest.mark.slow
def test_tiny_driver_overfits_twenty_frames(corpus, tmp_path):
    small = subset(corpus, tmp_path / "c20", 20)
    batch = first_batch(small, 20)
    torch.manual_seed(0)  # the model pd-train --seed 0 starts from
    before = _eval_waypoint_l1(DrivingModel(PRESETS["tiny"].encoder), batch)
    out = tmp_path / "ck"
    assert main(["driver", "--data", str(small), "--out", str(out), "--steps", "200", "--batch-size", "5",
                 "--quiet", "--train.augment_deg", "0", "--workers", "0"]) == 0
    model = DrivingModel(PRESETS["tiny"].encoder)
    checkpoint.load(checkpoint.latest(out), model, None, None)
    after = _eval_waypoint_l1(model, batch)
    # It starts near the prior (the speed held towards the target point), so it learns the rest: most of it (0.646
    # -> 0.226 m with the packages resolved on 2026-12-25 on scene version 1's images, 0.268 on version 2's).
    assert after < before / 2.2, (before, after)
    assert (out / "loss.png").stat().st_size > 5000
    rows = read_metrics(out / "metrics.jsonl")
    assert rows[-1]["step"] == 200 and rows[-1]["waypoint_l1"] < rows[0]["waypoint_l1"]


@pytest.mark.slow
def test_tiny_lm_overfits_and_writes_waypoints_the_codec_reads(corpus, tmp_path, monkeypatch):
    small = subset(corpus, tmp_path / "c4", 4)
    out = tmp_path / "lm"
    assert main(["lm", "--data", str(small), "--out", str(out), "--steps", "150", "--batch-size", "4",
                 "--quiet", "--workers", "0", "--train.warmup_steps", "10"]) == 0
    rows = read_metrics(out / "metrics.jsonl")
    assert rows[-1]["mle"] < 0.2 * rows[0]["mle"], (rows[0], rows[-1])
    state = checkpoint.read_state(checkpoint.latest(out))
    preset = Preset.from_dict(state["preset"])
    from promptdrive.trainer.lm import TextTokenizer

    tok = TextTokenizer.load(out / TOKENIZER_FILE)
    model = MultiModalLM(preset.encoder, TinyCausalLM(preset.lm, len(tok)), tok)
    checkpoint.load(checkpoint.latest(out), model, None, None)
    model.eval()
    batch = first_batch(small, 4, LM_COLUMNS)
    joint = model.encoder(batch)
    contexts = [model.context_ids(s, p) for s, p in zip(batch["system"], batch["prompt"])]
    texts = [tok.decode(ids) for ids in model.generate(contexts, joint, 160)]
    codec = NumberCodec()
    for text, truth in zip(texts, batch["waypoints"]):
        parsed = codec.parse(text)
        assert parsed.waypoints is not None and len(parsed.waypoints) == 4, text
        assert float((torch.tensor(parsed.waypoints) - truth).abs().mean()) < 0.5, text
    # The RL loss, on the trained model: the tokens it acts on spell exactly the action's parameters.
    seen = []

    def spy(logits, tokens, old, adv, mask, clip):
        seen.append((tokens.tolist(), mask.tolist(), adv.tolist()))
        return clipped_pg_loss(logits, tokens, old, adv, mask, clip)

    monkeypatch.setattr(rl, "clipped_pg_loss", spy)
    model.train()
    _, aux = model(batch)
    _, parts = rl.rl_loss(model, batch, aux, 2, 1, 0.2, 160, torch.Generator().manual_seed(0))
    assert len(seen) == 2 and -PARSE_PENALTY < parts["rl_reward"] <= 0, parts
    for tokens, mask, adv in seen:
        text = tok.decode(tokens)
        numbers = [text[a - 11:b - 11] for a, b in codec.parameter_spans("waypoints: " + text)]
        masked = [tok.decode([t]) for t, m in zip(tokens, mask) if m]
        assert all(set(piece) & set("0123456789.-+") for piece in masked)
        assert "".join(ch for ch in "".join(masked) if ch in "0123456789.-+") == "".join(numbers)
        assert len(numbers) >= 6 and all(a == 0 for a, m in zip(adv, mask) if not m), text
    monkeypatch.undo()
    # Reward-guided tuning from there: sampled actions parse, so the Monte Carlo rewards are errors in metres. One
    # update pass per sample: the default 4 PPO passes, with AdamW's second moments still those of this overfit
    # LM's tiny MLE gradients, break its text in one step (docs/training.md).
    assert main(["lm", "--data", str(small), "--out", str(out), "--steps", "152", "--batch-size", "4", "--quiet",
                 "--workers", "0", "--rl-weight", "0.5", "--train.rl_samples", "1", "--train.rl_rollouts", "1",
                 "--train.log_every", "1", "--train.rl_epochs", "1"]) == 0
    tuned = [r for r in read_metrics(out / "metrics.jsonl") if r["step"] > 150 and "rl" in r]
    assert [r["step"] for r in tuned] == [151, 152]
    assert all(-PARSE_PENALTY < r["rl_reward"] <= 0 and r["loss"] == pytest.approx(r["mle"] + 0.5 * r["rl"])
               for r in tuned), tuned


def test_rl_loss_has_gradient_only_on_number_tokens(corpus):
    batch = first_batch(corpus, 2, LM_COLUMNS)
    tok = train_tokenizer([t for t in batch["target"]] * 3, 300)
    text = batch["target"][0]
    start = text.index("waypoints")
    ids, _ = tok.encode(text)
    spans = token_spans(tok, ids)
    assert tok.decode(ids) == text  # byte-level BPE: what the LM writes, the codec reads as written
    numbers = NumberCodec().parameter_spans(text)
    assert len(numbers) == 8 + 3  # 4 waypoints × 2 and steer, throttle, brake
    assert all(a > start for a, _ in numbers)
    mask = torch.tensor([any(s < b and e > a for a, b in numbers) for s, e in spans])
    for (s, e), m in zip(spans, mask):
        assert m == bool(set(text[s:e].strip()) <= set("0123456789.-+") and text[s:e].strip()) or not m
    logits = torch.randn(len(ids), len(tok), requires_grad=True)
    tokens = torch.tensor(ids)
    with torch.no_grad():
        old = torch.log_softmax(logits, -1).gather(1, tokens[:, None])[:, 0]
    adv = torch.randn(len(ids))
    clipped_pg_loss(logits, tokens, old, adv, mask, 0.2).backward()
    per_token = logits.grad.abs().sum(1)
    assert float(per_token[~mask].max()) == 0.0
    assert bool((per_token[mask] > 0).all())


def test_resume_continues_at_the_same_step_and_loss(corpus, tmp_path):
    args = ["driver", "--data", str(corpus), "--batch-size", "2", "--quiet", "--workers", "2",
            "--train.log_every", "1", "--train.checkpoint_every", "3"]
    assert main(args + ["--out", str(tmp_path / "a"), "--steps", "6"]) == 0
    assert main(args + ["--out", str(tmp_path / "b"), "--steps", "3"]) == 0
    assert checkpoint.read_state(checkpoint.latest(tmp_path / "b"))["step"] == 3
    assert main(args + ["--out", str(tmp_path / "b"), "--steps", "6"]) == 0
    a = {r["step"]: r["loss"] for r in read_metrics(tmp_path / "a" / "metrics.jsonl")}
    b = {r["step"]: r["loss"] for r in read_metrics(tmp_path / "b" / "metrics.jsonl")}
    assert sorted(b) == [1, 2, 3, 4, 5, 6]
    for step in (4, 5, 6):
        assert b[step] == pytest.approx(a[step], rel=1e-5), step


def test_checkpoints_are_safetensors_and_pickle_is_refused(corpus, tmp_path):
    out = tmp_path / "ck"
    assert main(["driver", "--data", str(corpus), "--out", str(out), "--steps", "1", "--quiet", "--workers",
                 "0"]) == 0
    step = checkpoint.latest(out)
    assert sorted(p.name for p in step.iterdir()) == ["model.safetensors", "optimizer.safetensors", "state.json"]
    state = json.loads((step / "state.json").read_text())
    assert state["kind"] == "driver" and state["step"] == 1 and state["preset"]["encoder"]["c1"] == 16
    torch.save({"x": 1}, step / "model.pt")
    with pytest.raises(checkpoint.CheckpointProblem, match="safetensors only"):
        checkpoint.load(step, DrivingModel(PRESETS["tiny"].encoder), None, None)


@pytest.mark.parametrize("case, needle", [
    ("missing", "no such folder"),
    ("version", "corpus format 0.1"),
    ("mismatch", "encoder: c1 (16 there, 8 here)"),
    ("preset", "--preset 'huge'"),
    ("split", "no 'train' rows"),
    ("stream", "batch_size 4 there, 3 here"),
    ("camera", "no camera image (collect with --sensors all)"),
    ("info", "info.json: unreadable"),
    ("device", "--device 'cuda:x': not a torch device"),
])
def test_bad_input_exits_2_and_names_it(corpus, tmp_path, capsys, case, needle):
    data, out, extra = corpus, tmp_path / "ck", []
    if case == "missing":
        data = tmp_path / "nowhere"
    elif case == "version":
        data = tmp_path / "old"
        data.mkdir()
        info = json.loads((corpus / INFO_FILE).read_text())
        (data / INFO_FILE).write_text(json.dumps(dict(info, version="0.1")))
    elif case == "mismatch":
        assert main(["driver", "--data", str(corpus), "--out", str(out), "--steps", "1", "--quiet",
                     "--workers", "0"]) == 0
        extra = ["--steps", "2", "--encoder.c1", "8"]
    elif case == "stream":
        assert main(["driver", "--data", str(corpus), "--out", str(out), "--steps", "1", "--quiet",
                     "--workers", "0"]) == 0
        extra = ["--steps", "2", "--batch-size", "3"]
    elif case == "camera":  # raised in a DataLoader worker process
        data = subset(corpus, tmp_path / "nocam", 8, lambda row: dict(row, camera=None))
        extra = ["--workers", "1"]
    elif case == "preset":
        extra = ["--preset", "huge"]
    elif case == "device":
        extra = ["--device", "cuda:x"]
    elif case == "info":
        data = tmp_path / "garbled"
        data.mkdir()
        (data / INFO_FILE).write_text("{not json")
    elif case == "split":
        data = tmp_path / "empty"
        data.mkdir()
        info = json.loads((corpus / INFO_FILE).read_text())
        (data / INFO_FILE).write_text(json.dumps(dict(info, shards=[], counts={})))
    capsys.readouterr()
    assert main(["driver", "--data", str(data), "--out", str(out), "--quiet"]
                + (extra if "--workers" in extra else ["--workers", "0"] + extra)) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert "Traceback" not in err


# --- the flags generated from the preset's dataclasses --------------------------------------------------------------
def test_a_field_flag_overrides_the_preset_and_lands_in_the_saved_state(corpus, tmp_path):
    out = tmp_path / "ck"
    assert main(["driver", "--data", str(corpus), "--out", str(out), "--steps", "1", "--quiet", "--workers", "0",
                 "--encoder.c1", "8", "--encoder.fusion_anchors", "2", "11", "4", "4",
                 "--encoder.residual_prior", "false", "--train.lr_schedule", "cosine", "--lr", "5e-4"]) == 0
    saved = Preset.from_dict(json.loads((checkpoint.latest(out) / "state.json").read_text())["preset"])
    assert saved.encoder.c1 == 8 and saved.encoder.fusion_anchors == (2, 11, 4, 4)
    assert saved.encoder.residual_prior is False and saved.train.lr_schedule == "cosine" and saved.train.lr == 5e-4
    tiny = PRESETS["tiny"]  # what was not given keeps the preset's value
    assert saved.encoder.c2 == tiny.encoder.c2 and saved.lm == tiny.lm
    assert saved.train.batch_size == tiny.train.batch_size and saved.train.steps == 1


@pytest.mark.parametrize("argv, needle", [
    (["--encoder.c1", "many"], "argument --encoder.c1: expected an int, got 'many'"),
    (["--lr", "fast"], "argument --train.lr/--lr: expected a float, got 'fast'"),
    (["--encoder.residual_prior", "maybe"], "argument --encoder.residual_prior: expected true or false"),
    (["--encoder.fusion_anchors", "5", "22"], "argument --encoder.fusion_anchors: expected 4 arguments"),
    (["--train.nope", "1"], "unrecognized arguments: --train.nope"),
])
def test_a_flag_of_the_wrong_type_exits_2_naming_the_flag(tmp_path, capsys, argv, needle):
    with pytest.raises(SystemExit) as e:
        main(["driver", "--data", str(tmp_path), "--out", str(tmp_path / "ck"), *argv])
    assert e.value.code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "ck").exists()


def test_help_lists_every_preset_field_with_its_comment_type_and_the_presets_values(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "1000")  # no wrapping, so that each help reads as one line
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for section, cls in SECTIONS.items():
        comments = field_comments(cls)
        for f in fields(cls):
            assert comments[f.name], f"{section}.{f.name} has no comment to be its help"
            assert f"--{section}.{f.name} " in text and comments[f.name] in text, f.name
    assert "--encoder.c1 INT" in text and "channels after the first conv block" in text
    assert "[int; paper 72, quick 16, cpu 16, tiny 16]" in text
    assert "--train.lr FLOAT, --lr FLOAT" in text
    assert "[float; paper 0.0003, quick 0.001, cpu 0.001, tiny 0.001]" in text
    assert "--encoder.fusion_anchors INT INT INT INT" in text and "[4 ints; paper 5 22 8 8," in text


def test_the_deprecated_set_becomes_the_fields_flag_and_says_so(tmp_path, capsys):
    assert translate_set(["--set", "fusion_anchors=2,11,4,4", "--set=train.lr=0.1", "--quiet"]) == (
        ["--encoder.fusion_anchors", "2", "11", "4", "4", "--train.lr", "0.1", "--quiet"],
        ["--encoder.fusion_anchors 2 11 4 4", "--train.lr 0.1"])
    with pytest.raises(SystemExit) as e:
        main(["driver", "--data", str(tmp_path), "--out", str(tmp_path / "ck"), "--set", "c1=oops"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--set is deprecated" in err and "use --encoder.c1 oops" in err
    assert "argument --encoder.c1: expected an int, got 'oops'" in err


@pytest.mark.parametrize("bug", [ValueError, OSError, ImportError, FloatingPointError])
def test_a_bug_is_not_reported_as_bad_input(corpus, tmp_path, monkeypatch, capsys, bug):
    # These built-ins once all meant "bad input" to pd-train; raised by the code itself they are bugs.
    from promptdrive.trainer import loop

    def broken_driver_loss(*args, **kwargs):
        raise bug("a bug in the loss")

    monkeypatch.setattr(loop, "driver_loss", broken_driver_loss)
    with pytest.raises(bug, match="a bug in the loss") as raised:
        main(["driver", "--data", str(corpus), "--out", str(tmp_path / "ck"), "--steps", "1", "--quiet",
              "--workers", "0"])
    assert raised.traceback[-1].name == "broken_driver_loss"  # the frame that raised, not a re-raise
    assert "pd-train: error" not in capsys.readouterr().err


def test_hugging_face_causal_lm_trains_through_the_same_path(corpus, tmp_path):
    transformers = pytest.importorskip("transformers")
    small = subset(corpus, tmp_path / "c4", 4)
    rows = first_batch(small, 4, LM_COLUMNS)
    texts = rows["target"] + rows["prompt"] + rows["system"]
    tok = train_tokenizer(texts, 300)
    hf_tok = transformers.PreTrainedTokenizerFast(tokenizer_object=tok.tok, eos_token="<eos>", pad_token="<pad>",
                                                  bos_token="<bos>", additional_special_tokens=["<mm_tokens>"])
    model = transformers.GPT2LMHeadModel(transformers.GPT2Config(vocab_size=len(hf_tok), n_embd=32, n_layer=1,
                                                                 n_head=2, n_positions=512))
    path = tmp_path / "hf-lm"
    model.save_pretrained(path)
    hf_tok.save_pretrained(path)
    out = tmp_path / "ck"
    assert main(["lm", "--data", str(small), "--out", str(out), "--lm", str(path), "--steps", "3",
                 "--batch-size", "2", "--quiet", "--workers", "0", "--train.log_every", "1"]) == 0
    rows = read_metrics(out / "metrics.jsonl")
    assert len(rows) == 3 and all(math.isfinite(r["mle"]) for r in rows)
    assert not (out / TOKENIZER_FILE).exists()  # the HF model's own tokenizer was used
    state = checkpoint.read_state(checkpoint.latest(out))
    assert state["lm_path"] == str(path)
    # Cached generation through the HF model (left padding, position ids, past_key_values) is its greedy path.
    from promptdrive.trainer.lm import HFCausalLM, load_hf_tokenizer

    hf = load_hf_tokenizer(path)
    model = MultiModalLM(PRESETS["tiny"].encoder, HFCausalLM(path, hf), hf).eval()
    batch = first_batch(small, 2, LM_COLUMNS)
    with torch.no_grad():
        joint = model.encoder(batch)
    contexts = [model.context_ids(batch["system"][0], batch["prompt"][0]),
                model.context_ids(batch["system"][1], batch["prompt"][1])[:-5]]
    for i, (ctx, cont) in enumerate(zip(contexts, model.generate(contexts, joint, 6))):
        with torch.no_grad():
            logits = model.logits(torch.tensor([ctx + cont]), joint[i:i + 1])[0]
        logits[:, model.banned] = -math.inf
        assert cont and logits[len(ctx) - 1:len(ctx) - 1 + len(cont)].argmax(-1).tolist() == cont


@pytest.mark.slow
def test_torchrun_two_ranks_train_with_ddp(corpus, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "promptdrive.trainer.pd_train", "driver", "--data", str(corpus), "--out", str(out),
           "--steps", "2", "--batch-size", "2", "--quiet", "--workers", "0", "--train.log_every", "1"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    state = checkpoint.read_state(checkpoint.latest(out))
    assert state["world"] == 2 and state["step"] == 2
    rows = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in rows] == [1, 2]
    assert np.isfinite([r["loss"] for r in rows]).all()


def test_cached_generation_is_the_greedy_continuation(corpus):
    batch = first_batch(corpus, 2, LM_COLUMNS)
    tok = train_tokenizer([s + p + t for s, p, t in zip(batch["system"], batch["prompt"], batch["target"])], 300)
    torch.manual_seed(0)
    model = MultiModalLM(PRESETS["tiny"].encoder, TinyCausalLM(PRESETS["tiny"].lm, len(tok)), tok).eval()
    with torch.no_grad():
        joint = model.encoder(batch)
    contexts = [model.context_ids(batch["system"][0], batch["prompt"][0]),
                model.context_ids(batch["system"][1], batch["prompt"][1])[:-7]]  # rows of different lengths
    new = model.generate(contexts, joint, 12)
    for i, (ctx, cont) in enumerate(zip(contexts, new)):
        assert len(cont) == 12 and tok.mm_id not in cont
        # Recomputed without the cache, on this row alone, each new token is the argmax after its prefix.
        with torch.no_grad():
            logits = model.logits(torch.tensor([ctx + cont]), joint[i:i + 1])[0]
        logits[:, model.banned] = -math.inf
        assert logits[len(ctx) - 1:-1].argmax(-1).tolist() == cont


def test_the_lms_keyframe_weight_counts_a_keyframe_rows_target_tokens_that_many_times(corpus):
    """train.keyframe_weight for the LM (its copycat fix): the MLE over target tokens with a keyframe row's tokens
    weighted; 1 is the plain mean, and with no keyframe in the batch any weight is too."""
    batch = first_batch(corpus, 4, LM_COLUMNS)
    tok = train_tokenizer([s + p + t for s, p, t in zip(batch["system"], batch["prompt"], batch["target"])], 300)
    torch.manual_seed(0)
    model = MultiModalLM(PRESETS["tiny"].encoder, TinyCausalLM(PRESETS["tiny"].lm, len(tok)), tok).eval()
    with torch.no_grad():
        plain, _ = model(batch)
        ids, labels = model.sequences(batch)
        logits = model.logits(ids, model.encoder(batch))
        per_token = torch.nn.functional.cross_entropy(logits[:, :-1].transpose(1, 2), labels[:, 1:],
                                                      ignore_index=-100, reduction="none")
        counted = (labels[:, 1:] != -100).float()
        assert float(model(dict(batch, keyframe=torch.zeros(4)), 5.0)[0]) == pytest.approx(float(plain), rel=1e-5)
        keyframes = torch.tensor([1.0, 0.0, 0.0, 0.0])
        weight = (1.0 + 4.0 * keyframes)[:, None] * counted
        expected = float((per_token * weight).sum() / weight.sum())
        assert float(model(dict(batch, keyframe=keyframes), 5.0)[0]) == pytest.approx(expected, rel=1e-5)
        assert abs(expected - float(plain)) > 1e-4  # the keyframe row counts more


def test_keyframes_are_where_the_experts_action_changes():
    from promptdrive.trainer.data import is_keyframe

    assert is_keyframe(0.0, 0.4, 0.0, 1.0)  # drives off from a stop
    assert is_keyframe(5.0, 0.0, 0.6, 0.0)  # starts braking
    assert is_keyframe(5.0, 0.3, 0.0, 0.5)  # stops braking
    assert not is_keyframe(0.0, 0.0, 1.0, 1.0)  # a held stop
    assert not is_keyframe(6.0, 0.4, 0.0, 0.0)  # cruising
    assert not is_keyframe(5.0, 0.3, 0.0, 0.5, perturbed=True)  # the brake was the perturbation's


def test_the_keyframe_weight_counts_keyframe_rows_that_many_times():
    from promptdrive.trainer.driver import driver_loss

    gen = torch.Generator().manual_seed(0)
    out = {"waypoints": torch.rand(4, 4, 2, generator=gen), "controls": torch.rand(4, 3, generator=gen),
           "uncertainty_logit": torch.zeros(4)}
    batch = {"waypoints": torch.rand(4, 4, 2, generator=gen), "controls": torch.rand(4, 3, generator=gen),
             "waypoints_valid": torch.tensor([4, 4, 4, 0]), "uncertainty": -torch.ones(4),
             "keyframe": torch.tensor([1.0, 0.0, 0.0, 1.0])}
    plain, parts = driver_loss(out, batch)
    assert driver_loss(out, batch, keyframe_weight=1.0)[0] == plain  # 1: the loss as it was
    _, weighted = driver_loss(out, batch, keyframe_weight=5.0)
    wp = (out["waypoints"] - batch["waypoints"]).abs().mean((1, 2))
    ctl = (out["controls"] - batch["controls"]).abs().mean(1)
    # Row 0 is a valid keyframe (5x), rows 1, 2 count once, row 3's waypoints are not valid; its controls count 5x.
    assert weighted["waypoint_l1"] == pytest.approx(float((5 * wp[0] + wp[1] + wp[2]) / 7))
    assert weighted["control_l1"] == pytest.approx(float((5 * ctl[0] + ctl[1] + ctl[2] + 5 * ctl[3]) / 12))
    assert parts["waypoint_l1"] == pytest.approx(float(wp[:3].mean()))


def test_the_reacting_weight_counts_the_rows_where_the_expert_reacts_that_many_times():
    from promptdrive.trainer.data import REACTING_CAUSES
    from promptdrive.trainer.driver import driver_loss

    gen = torch.Generator().manual_seed(1)
    out = {"waypoints": torch.rand(3, 4, 2, generator=gen), "controls": torch.rand(3, 3, generator=gen),
           "uncertainty_logit": torch.zeros(3)}
    batch = {"waypoints": torch.rand(3, 4, 2, generator=gen), "controls": torch.rand(3, 3, generator=gen),
             "waypoints_valid": torch.tensor([4, 4, 4]), "uncertainty": -torch.ones(3),
             "keyframe": torch.tensor([1.0, 0.0, 0.0]), "reacting": torch.tensor([1.0, 1.0, 0.0])}
    wp = (out["waypoints"] - batch["waypoints"]).abs().mean((1, 2))
    _, parts = driver_loss(out, batch, keyframe_weight=2.0, reacting_weight=3.0)
    # Row 0: a keyframe where the expert reacts (2 × 3), row 1 reacts (3), row 2 neither (1).
    assert parts["waypoint_l1"] == pytest.approx(float((6 * wp[0] + 3 * wp[1] + wp[2]) / 10))
    assert "red_light" in REACTING_CAUSES and "lane" not in REACTING_CAUSES


def test_a_driver_with_the_last_control_hidden_does_not_read_it(corpus):
    from dataclasses import replace

    from promptdrive.trainer.data import DRIVER_COLUMNS, CorpusStream

    cfg = replace(PRESETS["tiny"].encoder, last_control_input=False)
    torch.manual_seed(0)
    model = DrivingModel(cfg).eval()
    batch = next(iter(CorpusStream(corpus, "train", DRIVER_COLUMNS, 2, 0, 0.0, cfg.lidar_input, infinite=False,
                                   workers=0)))
    other = dict(batch, last_control=torch.tensor([[0.5, 0.0, 1.0], [-0.3, 1.0, 0.0]]))
    with torch.no_grad():
        a, b = model(batch), model(other)
        seeing = DrivingModel(replace(cfg, last_control_input=True)).eval()
        seeing.load_state_dict(model.state_dict())
        c, d = seeing(batch), seeing(other)
    assert torch.equal(a["waypoints"], b["waypoints"]) and torch.equal(a["controls"], b["controls"])
    assert not torch.equal(c["waypoints"], d["waypoints"])  # the same weights, reading it


def test_affordance_labels_are_what_the_facts_say():
    from promptdrive.trainer.data import AFFORDANCE_CAUSES, LIGHT_AHEAD_M, STOP_SIGN_AHEAD_M, affordance_labels

    facts = {"cause": "red_light", "traffic_light": "red", "traffic_light_distance": 12.0, "stop_sign_distance": None,
             "lead_gap": 40.0}
    cause, flags, distances = affordance_labels(facts)
    assert AFFORDANCE_CAUSES[cause] == "red_light" and flags.tolist() == [1.0, 0.0, 0.0]
    assert np.allclose(distances, [12.0 / LIGHT_AHEAD_M, -1.0])  # the line's distance where its flag is set
    cause, flags, distances = affordance_labels(dict(facts, cause="follow", traffic_light="green",
                                                     stop_sign_distance=8.0, lead_gap=6.5))
    assert AFFORDANCE_CAUSES[cause] == "follow" and flags.tolist() == [0.0, 1.0, 1.0]  # a green light is no stop
    assert np.allclose(distances, [-1.0, 8.0 / STOP_SIGN_AHEAD_M])
    assert affordance_labels(dict(facts, traffic_light_distance=45.0))[1][0] == 0.0  # too far to count
    cause, flags, distances = affordance_labels(None)  # a row without facts: nothing to learn from
    assert cause == -1 and flags.tolist() == [-1.0, -1.0, -1.0] and distances.tolist() == [-1.0, -1.0]


def test_the_affordance_head_learns_from_the_facts_and_old_drivers_stay_loadable(corpus, tmp_path):
    """encoder.affordance_head: a fourth kind of query, trained on the facts' labels; off, the model is the one
    checkpoints were written of (the same parameter names and shapes)."""
    from dataclasses import replace

    from promptdrive.trainer.data import CorpusStream, driver_columns
    from promptdrive.trainer.driver import affordance_loss

    cfg = replace(PRESETS["tiny"].encoder, affordance_head=True)
    batch = next(iter(CorpusStream(corpus, "train", driver_columns(cfg), 8, 0, 0.0, cfg.lidar_input, infinite=False,
                                   workers=0)))
    assert batch["cause"].shape == (8,) and batch["affordances"].shape == (8, 3) and (batch["cause"] >= 0).all()
    assert batch["affordance_distances"].shape == (8, 2)
    # one batch, learnt: the labels reach the head through the loss
    model, first = fit_one_batch(cfg, batch, "affordance", affordance_weight=1.0)
    with torch.no_grad():
        assert float(affordance_loss(model(batch), batch)) < 0.5 * first
    plain = DrivingModel(PRESETS["tiny"].encoder)
    extra = set(model.state_dict()) - set(plain.state_dict())
    assert extra == {"affordance_head.weight", "affordance_head.bias"}
    assert plain.queries.shape[0] == model.queries.shape[0] - 1
    assert "cause_logits" not in plain(batch) and "facts" not in driver_columns(PRESETS["tiny"].encoder)


def test_the_affordance_positive_weight_counts_a_set_flag_that_many_times():
    """train.affordance_positive_weight: the flags' BCE is a weighted mean in which a set flag counts w times;
    unset labels (-1) count in neither."""
    import torch.nn.functional as F

    from promptdrive.trainer.driver import affordance_loss

    logits = torch.tensor([[2.0, -1.0, 0.5], [-0.3, 1.5, -2.0]])
    flags = torch.tensor([[1.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    out = {"cause_logits": torch.zeros(2, 3), "affordance_logits": logits,
           "affordance_distances": torch.full((2, 2), 0.5)}
    batch = {"cause": torch.tensor([-1, -1]), "affordances": flags,
             "affordance_distances": torch.full((2, 2), -1.0)}
    known = flags >= 0
    each = F.binary_cross_entropy_with_logits(logits[known], flags[known], reduction="none")
    weight = torch.where(flags[known] > 0.5, 4.0, 1.0)
    assert float(affordance_loss(out, batch, 4.0)) == pytest.approx(float((each * weight).sum() / weight.sum()))
    assert float(affordance_loss(out, batch)) == pytest.approx(float(each.mean()))
    # the set flags are the ones the model gets wrong least here, so counting them more lowers the loss
    assert float(affordance_loss(out, batch, 4.0)) < float(affordance_loss(out, batch))


def test_an_lm_starts_from_a_trained_drivers_encoder_frozen_or_tuned(corpus, tmp_path, capsys):
    """pd-train lm --encoder-from DRIVER: its joint token encoder starts as the driver's (the paper trains the
    driving model first and prompts its joint tokens); --freeze-encoder keeps it so; state.json says where from."""
    from safetensors.torch import load_file

    driver = tmp_path / "driver"
    assert main(["driver", "--data", str(corpus), "--out", str(driver), "--steps", "2", "--quiet",
                 "--workers", "0"]) == 0
    theirs = {k: v for k, v in load_file(str(checkpoint.latest(driver) / "model.safetensors")).items()
              if k.startswith("encoder.")}
    for frozen in (True, False):
        out = tmp_path / f"lm-{frozen}"
        flags = ["--freeze-encoder"] if frozen else []
        assert main(["lm", "--data", str(corpus), "--out", str(out), "--steps", "2", "--quiet", "--workers", "0",
                     "--encoder-from", str(driver), *flags]) == 0
        step = checkpoint.latest(out)
        state = json.loads((step / "state.json").read_text())
        record = state["encoder_from"]
        assert record["frozen"] is frozen and record["step"] == 2 and record["given"] == str(driver)
        assert record["model_sha256"] == json.loads((checkpoint.latest(driver) / "state.json").read_text())[
            "files"]["model.safetensors"]
        ours = load_file(str(step / "model.safetensors"))
        same = all(torch.equal(ours[k], v) for k, v in theirs.items())
        assert same is frozen  # frozen: the driver's to the bit; tuned: trained on from there
        # A resume with other flags than it started with is refused by name.
        capsys.readouterr()
        assert main(["lm", "--data", str(corpus), "--out", str(out), "--steps", "3", "--quiet", "--workers", "0",
                     *([] if frozen else ["--encoder-from", str(driver), "--freeze-encoder"])]) == 2
        assert "resuming needs the --encoder-from and --freeze-encoder it started with" in capsys.readouterr().err
    for flags, needle in [
        (["--freeze-encoder"], "--freeze-encoder needs --encoder-from"),
        (["--encoder-from", str(tmp_path / "lm-True")], "a lm checkpoint; expected a pd-train driver"),
        (["--encoder-from", str(driver), "--encoder.c1", "8"], "its encoder is not this lm's: c1 ("),
        (["--encoder-from", str(tmp_path)], "no pd-train checkpoint there"),
    ]:
        capsys.readouterr()
        assert main(["lm", "--data", str(corpus), "--out", str(tmp_path / "x"), "--steps", "1", "--quiet",
                     "--workers", "0", *flags]) == 2, flags
        assert needle in capsys.readouterr().err, flags
    assert main(["driver", "--data", str(corpus), "--out", str(tmp_path / "d2"), "--steps", "1", "--quiet",
                 "--workers", "0", "--encoder-from", str(driver)]) == 2
    assert "only an lm starts from a driver's encoder" in capsys.readouterr().err


def test_target_speed_classes_are_two_hot_and_their_expectation_is_the_speed():
    from promptdrive.trainer.driver import TARGET_SPEED_BINS, target_speed_classes

    speeds = torch.tensor([0.0, 1.0, 7.5, 14.0, 20.0, -1.0])
    classes = target_speed_classes(speeds)
    assert torch.allclose(classes.sum(1), torch.ones(6))
    assert ((classes > 0).sum(1) <= 2).all()
    expected = classes @ torch.tensor(TARGET_SPEED_BINS)
    assert torch.allclose(expected, torch.tensor([0.0, 1.0, 7.5, 14.0, 14.0, 0.0]))  # clipped to the bins
    assert classes[2, 3] == pytest.approx(0.25) and classes[2, 4] == pytest.approx(0.75)  # 7.5 between 6 and 8


def test_the_target_speed_head_reads_neither_the_speed_nor_the_last_control(corpus):
    """The head that decides whether to go: the same weights give the same classes whatever speed and last control
    the batch says (so a stop cannot predict its own continuation), and read the time stood unless it is hidden."""
    from dataclasses import replace

    from promptdrive.trainer.data import driver_columns

    cfg = replace(PRESETS["tiny"].encoder, residual_prior=True, target_speed_head=True)
    batch = first_batch(corpus, 2, driver_columns(cfg))
    assert batch["target_speed"].shape == (2,) and batch["stood"].shape == (2,)
    torch.manual_seed(0)
    model = DrivingModel(cfg).eval()
    moving = dict(batch, speed=torch.tensor([9.0, 0.0]), last_control=torch.tensor([[0.5, 0.0, 1.0], [0.0, 1.0, 0.0]]))
    stood = dict(batch, stood=torch.tensor([3.0, 1.5]))
    with torch.no_grad():
        a, b, c = model(batch), model(moving), model(stood)
        blind = DrivingModel(replace(cfg, stood_input=False)).eval()
        blind.load_state_dict(model.state_dict())
        d, e = blind(batch), blind(stood)
    assert torch.equal(a["target_speed_logits"], b["target_speed_logits"])
    assert not torch.equal(a["waypoints"], b["waypoints"])  # the path reads the speed
    assert not torch.equal(a["target_speed_logits"], c["target_speed_logits"])
    assert torch.equal(d["target_speed_logits"], e["target_speed_logits"])


def test_the_target_speed_head_learns_and_the_agent_drives_its_path_at_that_speed(corpus):
    from dataclasses import replace

    from promptdrive.common.definitions import N_WAYPOINTS, WAYPOINT_DT
    from promptdrive.trainer.data import driver_columns
    from promptdrive.trainer.driver import TARGET_SPEED_BINS, driven_plan, target_speed_loss

    cfg = replace(PRESETS["tiny"].encoder, target_speed_head=True)
    batch = first_batch(corpus, 8, driver_columns(cfg))
    model, first = fit_one_batch(cfg, batch, "target_speed_ce", target_speed_weight=1.0)
    with torch.no_grad():
        assert float(target_speed_loss(model(batch), batch)) < 0.5 * first
    # The plan driven. The head decides the speed: its waypoints' path at its speed (a drive-off though the
    # waypoints, a 2 m/s plan here, are slower), a hold where the 0 m/s class has the most, and `go_on` (a stop
    # sign's stop done) drives on at its moving classes' speed. Above `head_decides_below` (the ablation), the head
    # caps the moving waypoints: the slower wins.
    n = len(TARGET_SPEED_BINS)
    logits = torch.full((5, n), -20.0)
    logits[0, 4] = logits[1, 0] = logits[2, 0] = logits[3, 4] = logits[4, 0] = 20.0
    logits[2, 2] = 15.0  # a hold whose moving classes say 4 m/s
    logits[4, 0], logits[4, 1] = 20.0, 19.0  # moving: a hold
    straight = torch.tensor([[(1.0 * (k + 1), 0.0) for k in range(N_WAYPOINTS)]] * 5)
    out = {"waypoints": straight, "target_speed_logits": logits}
    batch = {"far_target": torch.tensor([[30.0, 0.0]] * 5), "speed": torch.tensor([0.0, 0.0, 0.0, 5.0, 5.0])}
    plan = driven_plan(out, batch, np.array([False, False, True, False, False]), head_decides_below=0.3)
    assert np.allclose(plan[0], [(8.0 * WAYPOINT_DT * (k + 1), 0.0) for k in range(N_WAYPOINTS)])
    assert np.allclose(plan[1], 0.0) and np.allclose(plan[4], 0.0)
    assert np.allclose(plan[2], [(4.0 * WAYPOINT_DT * (k + 1), 0.0) for k in range(N_WAYPOINTS)], atol=1e-3)
    assert np.allclose(plan[3], straight[3].numpy())  # moving at 8 m/s allowed: the 2 m/s plan stands
    by_default = driven_plan(out, batch, np.array([False, False, True, False, False]))
    assert np.allclose(by_default[3], plan[0]) and np.allclose(by_default[[0, 1, 2, 4]], plan[[0, 1, 2, 4]])
    assert np.array_equal(driven_plan({"waypoints": straight}, {}), straight.numpy())  # no head: its waypoints
    # Pulling away at 0.5 m/s, the waypoints (2 m/s here) are driven capped by the head (8 m/s) where the head
    # decides only at a standstill (0.3 m/s: the copycat's crawl); where it decides below 3 m/s, its 8 m/s.
    crawling = {"far_target": torch.tensor([[30.0, 0.0]]), "speed": torch.tensor([0.5])}
    one = {"waypoints": straight[:1], "target_speed_logits": logits[:1]}
    assert np.allclose(driven_plan(one, crawling, None, 0.3)[0], straight[0].numpy())
    assert np.allclose(driven_plan(one, crawling, None, 3.0)[0], [(8.0 * WAYPOINT_DT * (k + 1), 0.0)
                                                                  for k in range(N_WAYPOINTS)])
