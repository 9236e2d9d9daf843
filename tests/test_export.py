"""pd-export end to end on a real corpus of three routes (one per split): chat (TRL), llava and lerobot (v3.0)."""

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.datasets.format import CORPUS_VERSION, INFO_FILE, SPLITS, CorpusInfo, ShardWriter, open_corpus
from promptdrive.descriptor.describe import Sampling, describe_run
from promptdrive.descriptor.export import EXPORT_FILE, KINDS
from promptdrive.descriptor.pd_export import main
from promptdrive.descriptor.render import COMMAND_TEXT, MM_TOKENS

datasets = pytest.importorskip("datasets")

# Route k is driven in town k % 3: spider-small-v1 route 0 falls in validation by the split rule, grid-small-v1
# route 1 in train, and grid-stop-v1 is held out as the test town.
TOWNS = ["spider-small-v1", "grid-small-v1", "grid-stop-v1"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "run"
    collect(CollectConfig(routes=3, towns=TOWNS, route_length=100.0, seed=3), out, 2, quiet=True)
    return out


@pytest.fixture(scope="module")
def corpus(run):
    out = run.parent / "corpus"
    describe_run(run, out, test_towns=("grid-stop-v1",), quiet=True, workers=2)
    info = open_corpus(out)
    assert all(info.counts[s] > 0 for s in SPLITS), info.counts  # the fixture exercises every split
    return out


@pytest.fixture(scope="module")
def rows(corpus):
    """The corpus's rows by sample id, as its shards hold them."""
    out = {}
    for shard in open_corpus(corpus).shards:
        for row in pq.read_table(corpus / shard["path"]).to_pylist():
            out[row["sample_id"]] = row
    return out


def exported(corpus: Path, kind: str, *flags: str) -> Path:
    out = corpus.parent / f"export-{kind}"
    if not out.exists():
        assert main([kind, str(corpus), str(out), "--quiet", *flags]) == 0
    return out


@pytest.fixture(scope="module")
def chat(corpus):
    return exported(corpus, "chat")


@pytest.fixture(scope="module")
def llava(corpus):
    return exported(corpus, "llava")


@pytest.fixture(scope="module")
def lerobot(corpus):
    return exported(corpus, "lerobot")


def user_prompt(content: list[dict]) -> str:
    """The corpus's prompt from a user turn: the image item back to the placeholder."""
    return "".join(MM_TOKENS if c["type"] == "image" else c["text"] for c in content)


def test_chat_loads_with_hugging_face_datasets_and_gives_the_corpus_back(corpus, chat, rows):
    info = open_corpus(corpus)
    files = {s: str(chat / "data" / f"{s}-*.parquet") for s in SPLITS}
    # A cache of its own: Hugging Face's shared cache can hand back another run's rows for the same file paths.
    hf = datasets.load_dataset("parquet", data_files=files, cache_dir=str(chat.parent / "hf-cache"))
    assert {s: hf[s].num_rows for s in SPLITS} == {s: info.counts[s] for s in SPLITS}
    first = hf["train"][0]
    assert first["images"][0].size == (704, 160)  # decoded as a PIL image, TRL's `images`
    raw = hf.cast_column("images", datasets.List(datasets.Image(decode=False)))
    for split in SPLITS:
        for r in raw[split]:
            row = rows[r["sample_id"]]
            assert row["split"] == split
            system, user, assistant = r["messages"]
            assert [m["role"] for m in r["messages"]] == ["system", "user", "assistant"]
            assert system["content"] == [{"type": "text", "text": row["system"]}]
            assert [c["type"] for c in user["content"]].count("image") == 1 == len(r["images"])
            assert user_prompt(user["content"]) == row["prompt"]
            assert assistant["content"] == [{"type": "text", "text": row["target"]}]
            assert r["images"][0]["bytes"] == row["camera"]["bytes"]
    # The folder loads through its card too, with the same splits.
    again = datasets.load_dataset(str(chat), cache_dir=str(chat.parent / "hf-cache"))
    assert {s: n for s, n in again.num_rows.items()} == hf.num_rows


def test_chat_jsonl_holds_the_same_messages_without_the_images(chat, rows):
    table = {s: pq.read_table(chat / "data" / f"{s}-00000.parquet").to_pylist() for s in SPLITS}
    for split in SPLITS:
        lines = [json.loads(line) for line in (chat / "jsonl" / f"{split}.jsonl").read_text().splitlines()]
        assert [x["sample_id"] for x in lines] == [r["sample_id"] for r in table[split]]
        for line in lines:
            assert set(line) == {"sample_id", "messages"}
            user = line["messages"][1]["content"]
            assert {"type": "image"} in user
            assert user_prompt(user) == rows[line["sample_id"]]["prompt"]
            assert line["messages"][2]["content"][0]["text"] == rows[line["sample_id"]]["target"]


# A LLaVA-1.5-like template: an image item renders as <image>; the assistant's text is marked for the loss mask.
CHAT_TEMPLATE = (
    "{%- for m in messages -%}"
    "{%- if m.role == 'assistant' -%}ASSISTANT: {% generation %}{{ m.content[0].text }}<eos>{% endgeneration %}"
    "{%- else -%}{{ m.role | upper ~ ': ' }}"
    "{%- for c in m.content -%}{{ '<image>' if c.type == 'image' else c.text }}{%- endfor -%}{{ '\\n' }}"
    "{%- endif -%}{%- endfor -%}")


def test_a_hugging_face_chat_template_renders_the_turns_and_masks_the_target(chat, rows):
    transformers = pytest.importorskip("transformers")
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    ds = datasets.load_dataset("parquet", data_files=str(chat / "data" / "train-*.parquet"),
                               cache_dir=str(chat.parent / "hf-cache"))["train"]
    texts = [c["text"] for turns in ds["messages"] for t in turns for c in t["content"] if c["text"]]
    bpe = Tokenizer(models.BPE(unk_token="<unk>"))
    bpe.pre_tokenizer, bpe.decoder = pre_tokenizers.ByteLevel(add_prefix_space=False), decoders.ByteLevel()
    bpe.train_from_iterator(texts, trainers.BpeTrainer(vocab_size=400, special_tokens=["<unk>", "<image>", "<eos>"],
                                                       initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=bpe, unk_token="<unk>", eos_token="<eos>",
                                               chat_template=CHAT_TEMPLATE)
    for example in ds.select(range(3)):
        row = rows[example["sample_id"]]
        text = tok.apply_chat_template(example["messages"], tokenize=False)
        assert text == (f"SYSTEM: {row['system']}\nUSER: {row['prompt'].replace(MM_TOKENS, '<image>')}\n"
                        f"ASSISTANT: {row['target']}<eos>")
        encoded = tok.apply_chat_template(example["messages"], tokenize=True, return_dict=True,
                                          return_assistant_tokens_mask=True)
        ids, mask = encoded["input_ids"], encoded["assistant_masks"]
        assert tok.convert_tokens_to_ids("<image>") in ids
        assert tok.decode([i for i, m in zip(ids, mask) if m]) == row["target"] + "<eos>"


def test_llava_conversations_and_their_images_give_the_corpus_back(corpus, llava, rows):
    info = open_corpus(corpus)
    seen = set()
    for split in SPLITS:
        records = json.loads((llava / f"{split}.json").read_text())
        assert len(records) == info.counts[split]
        for rec in records:
            row = rows[rec["id"]]
            assert row["split"] == split
            human, gpt = rec["conversations"]
            assert (human["from"], gpt["from"]) == ("human", "gpt")
            assert human["value"].count("<image>") == 1 and MM_TOKENS not in human["value"]
            assert human["value"].replace("<image>", MM_TOKENS) == row["prompt"]
            assert gpt["value"] == row["target"] and rec["system"] == row["system"]
            assert (llava / rec["image"]).read_bytes() == row["camera"]["bytes"]
            seen.add(rec["id"])
    assert seen == set(rows)


def lerobot_hf_features(info: dict):
    """The `datasets` features LeRobot loads its data files with (lerobot.datasets.utils.
    get_hf_features_from_features, as its v3.0 code reads them): its own loader casts our files to these."""
    out = {}
    for key, ft in info["features"].items():
        shape = tuple(ft["shape"])
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif shape == (1,):
            out[key] = datasets.Value(ft["dtype"])
        else:
            assert len(shape) == 1, key
            out[key] = datasets.List(datasets.Value(ft["dtype"]), length=shape[0])
    return datasets.Features(out)


def load_lerobot(root: Path):
    """(info, frames, episodes, tasks) read the way LeRobot v3.0 reads them: the data and episode files as
    `datasets` Datasets, the tasks with pandas (its index is the task text)."""
    import pandas as pd

    info = json.loads((root / "meta" / "info.json").read_text())
    data = sorted((root / "data").glob("*/*.parquet"))
    frames = datasets.Dataset.from_parquet([str(p) for p in data], features=lerobot_hf_features(info))
    episodes = datasets.Dataset.from_parquet([str(p) for p in sorted((root / "meta" / "episodes").glob("*/*.parquet"))])
    return info, frames, episodes, pd.read_parquet(root / "meta" / "tasks.parquet")


def test_lerobot_v3_layout_holds_every_route_as_an_episode(corpus, lerobot, rows):
    corpus_info = open_corpus(corpus)
    info, frames, episodes, tasks = load_lerobot(lerobot)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2  # pd-collect records 2 frames a second
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert (lerobot / "data" / "chunk-000" / "file-000.parquet").is_file()
    assert info["features"]["observation.images.camera"] == {"dtype": "image", "shape": [160, 704, 3],
                                                             "names": ["height", "width", "channels"]}
    assert info["features"]["action"]["names"] == ["steer", "throttle", "brake"]
    assert info["features"]["observation.state"]["names"][:4] == ["speed", "prev_steer", "prev_throttle",
                                                                  "prev_brake"]
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert info["features"][key]["shape"] == [1]
    n = sum(corpus_info.counts.values())
    assert info["total_frames"] == frames.num_rows == n and info["total_episodes"] == episodes.num_rows == 3
    assert tasks.index.name == "task" and info["total_tasks"] == len(tasks)
    task_of = {int(i): text for text, i in tasks["task_index"].items()}

    source = json.loads((lerobot / EXPORT_FILE).read_text())["episodes"]
    assert frames["index"] == list(range(n))
    order = {row["sample_id"]: row for row in rows.values()}
    raw = frames.cast_column("observation.images.camera", datasets.Image(decode=False))
    for ep in episodes:
        e = ep["episode_index"]
        span = range(ep["dataset_from_index"], ep["dataset_to_index"])
        assert ep["length"] == len(span) and ep["data/chunk_index"] == 0 and ep["data/file_index"] == 0
        split = source[e]["split"]
        lo, hi = map(int, info["splits"][split].split(":"))
        assert lo <= e < hi
        route = sorted((r for r in order.values() if r["route"] == source[e]["route"]), key=lambda r: r["frame"])
        assert len(route) == len(span) and all(r["split"] == split for r in route)
        assert ep["tasks"] == list(dict.fromkeys(COMMAND_TEXT[r["command"]] for r in route))
        for k, row in zip(span, route):
            f = raw[k]
            assert f["episode_index"] == e and f["frame_index"] == k - span.start
            assert f["timestamp"] == pytest.approx((k - span.start) / info["fps"], abs=1e-6)
            assert np.array_equal(np.float32(f["action"]), np.float32([row["steer"], row["throttle"], row["brake"]]))
            assert np.array_equal(np.float32(f["observation.state"]), np.float32(
                [row["speed"], row["prev_steer"], row["prev_throttle"], row["prev_brake"], row["facts"]["target_x"],
                 row["facts"]["target_y"]]))
            assert f["observation.images.camera"]["bytes"] == row["camera"]["bytes"]
            assert task_of[f["task_index"]] == COMMAND_TEXT[row["command"]]
    assert frames[0]["observation.images.camera"].size == (704, 160)


def test_lerobot_stats_are_those_of_the_frames(lerobot):
    _, frames, episodes, _ = load_lerobot(lerobot)
    stats = json.loads((lerobot / "meta" / "stats.json").read_text())
    action = np.asarray(frames["action"], np.float64)
    assert stats["action"]["mean"] == pytest.approx(action.mean(0))
    assert stats["action"]["std"] == pytest.approx(action.std(0), abs=1e-9)
    assert stats["action"]["min"] == pytest.approx(action.min(0)) and stats["action"]["count"] == [len(action)]
    first = episodes[0]
    assert first["stats/action/max"] == pytest.approx(action[:first["length"]].max(0))
    # Image stats per channel (RGB in [0, 1], shape (3, 1, 1)), from the decoded frames.
    pixels = np.stack([np.asarray(img, np.float64) / 255 for img in frames["observation.images.camera"]])
    camera = stats["observation.images.camera"]
    assert np.asarray(camera["mean"]).shape == (3, 1, 1)
    assert np.ravel(camera["mean"]) == pytest.approx(pixels.mean((0, 1, 2)))
    assert np.ravel(camera["std"]) == pytest.approx(pixels.std((0, 1, 2)))
    assert np.ravel(camera["max"]) == pytest.approx(pixels.max((0, 1, 2)))


def test_lerobot_rolls_to_a_new_data_file_after_an_episode_past_the_size(corpus, tmp_path):
    from promptdrive.descriptor.export import export

    out = tmp_path / "small-files"
    export("lerobot", corpus, out, quiet=True, data_file_bytes=1)  # every episode takes a file past 1 byte
    info, frames, episodes, _ = load_lerobot(out)
    assert sorted(p.name for p in (out / "data" / "chunk-000").iterdir()) == [f"file-00{i}.parquet" for i in range(3)]
    assert episodes["data/file_index"] == [0, 1, 2]
    for ep in episodes:
        path = out / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        assert pq.read_table(path, columns=["index"]).column("index").to_pylist() == list(
            range(ep["dataset_from_index"], ep["dataset_to_index"]))
    assert frames.num_rows == info["total_frames"]


def test_lerobot_loads_with_lerobot_itself(lerobot):
    lerobot_datasets = pytest.importorskip("lerobot.datasets.lerobot_dataset")  # not installed here: heavy deps
    ds = lerobot_datasets.LeRobotDataset("promptdrive/export-test", root=lerobot)
    info = json.loads((lerobot / "meta" / "info.json").read_text())
    assert len(ds) == info["total_frames"] and ds.meta.total_episodes == info["total_episodes"]
    assert tuple(ds[0]["observation.images.camera"].shape) == (3, 160, 704)


@pytest.mark.parametrize("kind", KINDS)
def test_every_export_records_the_corpus_it_came_from(corpus, kind):
    meta = json.loads((exported(corpus, kind) / EXPORT_FILE).read_text())
    info = open_corpus(corpus)
    assert meta["format"] == "promptdrive-export" and meta["kind"] == kind
    assert meta["corpus"]["path"] == str(corpus.resolve()) and meta["corpus"]["version"] == info.version
    assert meta["corpus"]["info_sha256"] == hashlib.sha256((corpus / INFO_FILE).read_bytes()).hexdigest()
    assert meta["corpus"]["source_run"] == info.source_run and meta["corpus"]["counts"] == info.counts
    if kind == "lerobot":
        assert meta["counts"] == {"episodes": 3, "frames": sum(info.counts.values())}
        assert sorted(e["split"] for e in meta["episodes"]) == sorted(SPLITS)
    else:
        assert meta["counts"] == {s: info.counts[s] for s in SPLITS}


def an_old_corpus(corpus: Path, tmp: Path) -> Path:
    old = tmp / "old"
    shutil.copytree(corpus, old)
    info = json.loads((old / INFO_FILE).read_text())
    info["version"] = "1.0"
    (old / INFO_FILE).write_text(json.dumps(info))
    return old


def a_damaged_corpus(corpus: Path, tmp: Path) -> Path:
    damaged = tmp / "damaged"
    shutil.copytree(corpus, damaged)
    shard = damaged / open_corpus(damaged).shards[0]["path"]
    shard.write_bytes(shard.read_bytes()[:-100])
    return damaged


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("make, needle", [
    (an_old_corpus, f"corpus format 1.0, this PromptDrive reads {CORPUS_VERSION}"),
    (a_damaged_corpus, "bytes, info.json lists"),
    (lambda corpus, tmp: tmp, "no corpus here"),
])
def test_a_bad_corpus_exits_2_naming_it_and_writes_nothing(corpus, tmp_path, capsys, kind, make, needle):
    bad = make(corpus, tmp_path)
    out = tmp_path / "out"
    capsys.readouterr()
    assert main([kind, str(bad), str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert needle in err and str(bad) in err and err.count("\n") == 1, err
    assert not out.exists() and not list(tmp_path.glob("out.tmp-*"))


def test_lerobot_refuses_a_corpus_with_frames_left_out(run, tmp_path, capsys):
    sparse = tmp_path / "sparse"
    describe_run(run, sparse, quiet=True, sampling=Sampling(cruise_keep=0.2))
    assert open_corpus(sparse).cruise_dropped > 0
    assert main(["lerobot", str(sparse), str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"CORPUS {sparse}: route " in err and "a LeRobot episode needs every frame" in err
    assert "--cruise-keep 1" in err
    assert main(["chat", str(sparse), str(tmp_path / "chat"), "--quiet"]) == 0  # a row is a conversation there


def two_placeholder_corpus(corpus: Path, out: Path, bad_row: int) -> Path:
    """The corpus's train rows, row `bad_row` with a second placeholder, written by the corpus's own writer."""
    src = open_corpus(corpus)
    rows = pq.read_table(corpus / next(s for s in src.shards if s["split"] == "train")["path"]).to_pylist()
    rows[bad_row]["prompt"] += MM_TOKENS
    writer = ShardWriter(out, "train", row_group_rows=8)
    for row in rows:
        writer.add(row)
    info = CorpusInfo(counts={"train": len(rows)}, task_counts={"1": len(rows)}, source_run=src.source_run,
                      shards=writer.close())
    (out / INFO_FILE).write_text(info.to_json())
    return out


@pytest.mark.parametrize("kind", ["chat", "llava"])
def test_a_failed_export_leaves_the_previous_one_as_it_was(corpus, tmp_path, capsys, kind):
    out = tmp_path / "out"
    assert main([kind, str(corpus), str(out), "--quiet"]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    bad = two_placeholder_corpus(corpus, tmp_path / "bad", bad_row=40)  # llava has written 40 images by then
    capsys.readouterr()
    assert main([kind, str(bad), str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"pd-export: error: CORPUS {bad}: sample ") and f"holds 2 {MM_TOKENS} placeholders" in err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not list(tmp_path.glob("out.tmp-*")) and not list(tmp_path.glob("out.old-*"))


def test_an_export_replaces_its_own_kind_only(corpus, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["llava", str(corpus), str(out), "--quiet"]) == 0
    # A file the previous export wrote and this one does not is replaced; a file of the user's is kept, and said.
    meta = json.loads((out / EXPORT_FILE).read_text())
    assert "images/stale.jpg" not in meta["contents"] and "train.json" in meta["contents"]
    meta["contents"].append("images/stale.jpg")
    (out / EXPORT_FILE).write_text(json.dumps(meta))
    (out / "images" / "stale.jpg").write_bytes(b"an image of an earlier export")
    (out / "images" / "mine.txt").write_text("my notes\n")
    capsys.readouterr()
    assert main(["llava", str(corpus), str(out), "--quiet"]) == 0
    assert f"pd-export: {out}: kept 1 file(s) it did not write (yours): images/mine.txt" in capsys.readouterr().err
    assert not (out / "images" / "stale.jpg").exists() and (out / "images" / "mine.txt").read_text() == "my notes\n"
    assert "images/mine.txt" not in json.loads((out / EXPORT_FILE).read_text())["contents"]
    # A file of the user's where the new export writes (one the old export did not write): refused, nothing changed.
    meta = json.loads((out / EXPORT_FILE).read_text())
    meta["contents"].remove("train.json")
    (out / EXPORT_FILE).write_text(json.dumps(meta))
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main(["llava", str(corpus), str(out), "--quiet"]) == 2
    assert "holds train.json, which this build did not write before and writes now" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not list(tmp_path.glob("out.tmp-*")) and not list(tmp_path.glob("out.old-*"))
    assert main(["chat", str(corpus), str(out), "--quiet"]) == 2
    assert "OUT" in capsys.readouterr().err and (out / "train.json").is_file()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me\n")
    assert main(["lerobot", str(corpus), str(mine), "--quiet"]) == 2
    assert "exists and is not a PromptDrive lerobot export" in capsys.readouterr().err
    assert (mine / "notes.txt").read_text() == "keep me\n" and len(list(mine.iterdir())) == 1
    assert main(["chat", str(corpus), str(corpus / "data"), "--quiet"]) == 2
    assert "lies inside the corpus" in capsys.readouterr().err


def test_a_bad_flag_exits_2_naming_it(corpus, tmp_path, capsys):
    assert main(["lerobot", str(corpus), str(tmp_path / "out"), "--file-mb", "0"]) == 2
    assert "--file-mb must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["parquet", str(corpus), str(tmp_path / "out")])
    assert e.value.code == 2


def test_only_an_exports_own_temporary_folders_are_cleaned_up(corpus, tmp_path, capsys):
    out = tmp_path / "demo-chat"
    # A user's folder and an input corpus whose names look like a temporary one, of no running process.
    mine = tmp_path / "demo-chat.tmp-2024"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me\n")
    named = tmp_path / "demo-chat.tmp-999999"
    shutil.copytree(corpus, named)
    # A killed export's folder: it holds the mark an export writes, with the dead pid.
    dead = 2 ** 22 + 12345  # above Linux's pid range: no process has it
    killed = tmp_path / f"demo-chat.tmp-{dead}"
    killed.mkdir()
    (killed / ".pd-export-temporary").write_text(f"{dead}\n")
    assert main(["chat", str(named), str(out), "--quiet"]) == 0
    assert (mine / "notes.txt").read_text() == "keep me\n"
    assert (named / "info.json").is_file() and not killed.exists()
    # One of this process's name that is not an export's is refused, not replaced.
    own = tmp_path / f"other.tmp-{os.getpid()}"
    own.mkdir()
    capsys.readouterr()
    assert main(["chat", str(corpus), str(tmp_path / "other"), "--quiet"]) == 2
    assert "is not an export's temporary folder" in capsys.readouterr().err and own.is_dir()
