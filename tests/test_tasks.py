"""Tasks 2 and 3 on real routes: error data mined from drivers of known faults, described into re-query and
correction rows; what they teach is checked against the logs' facts and the proposals' numbers."""

import hashlib
import json
from collections import Counter

import numpy as np
import pyarrow.dataset as pads
import pytest

torch = pytest.importorskip("torch", reason="mining needs torch: pip install 'promptdrive[train]'")

from promptdrive.collector.collect import collect  # noqa: E402
from promptdrive.collector.config import CollectConfig  # noqa: E402
from promptdrive.collector.reader import RouteLog  # noqa: E402
from promptdrive.common.definitions import REQUERY_DISAGREEMENT  # noqa: E402
from promptdrive.datasets.format import open_corpus  # noqa: E402
from promptdrive.descriptor.codec import NumberCodec  # noqa: E402
from promptdrive.descriptor.describe import Sampling, describe_run  # noqa: E402
from promptdrive.descriptor.facts import Proposal, facts_of  # noqa: E402
from promptdrive.descriptor.lint import consistency  # noqa: E402
from promptdrive.descriptor.pd_describe import main as pd_describe  # noqa: E402
from promptdrive.descriptor.render import Rendered  # noqa: E402
from promptdrive.descriptor.tasks import TaskMix  # noqa: E402
from promptdrive.evaluator.mine import mine  # noqa: E402

codec = NumberCodec()
FAKE_CHECKPOINT = {"checkpoint": "tests/faulty-driver", "checkpoint_sha256": "ab" * 32}


def perfect(batch):
    """The expert's own labels as the driver's outputs."""
    return {"waypoints": batch["waypoints"].numpy(), "controls": batch["controls"].numpy(),
            "uncertainty": np.zeros(len(batch["speed"]), dtype=np.float32)}


def faulty(batch):
    """The expert's labels with one known fault per frame, chosen by the frame's id: none, the pedals swapped
    (brakes where the expert drives, drives where it brakes), the steer mirrored and pushed, the path halved."""
    wp, ctl = batch["waypoints"].numpy().copy(), batch["controls"].numpy().copy()
    for i, sid in enumerate(batch["sample_id"]):
        kind = int(hashlib.sha256(sid.encode()).hexdigest(), 16) % 4
        if kind == 1:
            ctl[i, 1], ctl[i, 2] = (0.0, 0.8) if ctl[i, 2] == 0 else (0.6, 0.0)
        elif kind == 2:
            ctl[i, 0] = -ctl[i, 0] - 0.3 * (1 if ctl[i, 0] >= 0 else -1)
        elif kind == 3:
            wp[i] *= 0.4
    return {"waypoints": wp, "controls": ctl, "uncertainty": np.full(len(ctl), 0.5, dtype=np.float32)}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("tasks")
    collect(CollectConfig(routes=3, towns=["grid-v1", "spider-v1"], route_length=200.0, seed=4, density="high"),
            root / "run", 2, quiet=True)
    describe_run(root / "run", root / "c1", quiet=True)
    return root


@pytest.fixture(scope="module")
def mined(run):
    mine(run / "c1", run / "mined-faulty", faulty, source=FAKE_CHECKPOINT, quiet=True)
    mine(run / "c1", run / "mined-perfect", perfect, source=FAKE_CHECKPOINT, quiet=True)
    return run


@pytest.fixture(scope="module")
def tasks_corpus(mined):
    out = mined / "c3"
    assert pd_describe([str(mined / "run"), "--out", str(out), "--tasks", "1,2,3", "--errors",
                        str(mined / "mined-faulty"), "--keep-share", "0.3", "--quiet"]) == 0
    return out


def rows(corpus, columns=None):
    return pads.dataset(sorted((corpus / "data").glob("*.parquet")), format="parquet").to_table(
        columns=columns).to_pylist()


@pytest.fixture(scope="module")
def facts_by_id(run):
    out = {}
    for log in sorted((run / "run" / "routes").glob("*.mcap")):
        for frame in RouteLog(log).frames(sensors=False):
            f = facts_of(frame)
            out[f.sample_id] = f
    return out


def proposal_of(row) -> Proposal:
    p = row["proposal"]
    return Proposal.of(p["waypoints"], p["steer"], p["throttle"], p["brake"], p["pid_steer"], p["pid_throttle"],
                       p["pid_brake"], p["uncertainty"])


def test_a_perfect_driver_gives_no_error_rows_only_keep_rows(mined, tmp_path):
    out = tmp_path / "c"
    assert pd_describe([str(mined / "run"), "--out", str(out), "--tasks", "1,2,3", "--errors",
                        str(mined / "mined-perfect"), "--keep-share", "0.5", "--quiet"]) == 0
    got = rows(out, ["task", "error", "error_rule", "target"])
    tasks = Counter(r["task"] for r in got)
    assert tasks[2] == 0 and tasks[3] > 0 and tasks[1] > 100
    assert {r["error"] for r in got} == {0} and {r["error_rule"] for r in got} == {""}
    assert all(("keep" in r["target"].split("\n")[0].lower() or "nothing to correct" in r["target"])
               for r in got if r["task"] == 3)
    info = open_corpus(out)
    assert info.error_data["error_frames"] == 0 and info.error_data["keep_rows"] == tasks[3]


def test_the_task_draw_is_20_80_over_thousands_of_error_frames():
    mix = TaskMix((1, 2, 3))
    drawn = Counter(t for k in range(5000) for t in mix.tasks_of(f"run/{k // 300:05d}/{k % 300:05d}", True, 1.0))
    assert sum(drawn.values()) == 5000
    assert abs(drawn[2] / 5000 - 0.2) <= 0.03
    kept = sum(len(mix.tasks_of(f"run/00000/{k:05d}", False, 1.0)) for k in range(5000))
    assert abs(kept / 5000 - mix.keep_share) <= 0.03


def test_a_re_query_row_needs_the_disagreement_the_agent_re_queries_on():
    from promptdrive.common.definitions import REQUERY_DISAGREEMENT

    ids = [f"run/00000/{k:05d}" for k in range(2000)]
    mix = TaskMix((1, 2, 3))
    # At or under the trigger the lm agent would never re-query: those error frames are corrections.
    assert {t for i in ids for t in mix.tasks_of(i, True, REQUERY_DISAGREEMENT)} == {3}
    over = Counter(t for i in ids for t in mix.tasks_of(i, True, REQUERY_DISAGREEMENT + 0.01))
    assert over[2] > 300 and over[3] > 1200
    # Task 2 alone: no row where it would not be asked.
    assert not any(TaskMix((1, 2)).tasks_of(i, True, 0.1) for i in ids)
    assert TaskMix((1, 2, 3)).to_dict()["requery_above"] == REQUERY_DISAGREEMENT


def test_error_frames_become_task_2_or_3_and_info_counts_them(tasks_corpus):
    got = rows(tasks_corpus, ["sample_id", "task", "error", "error_rule", "split"])
    by_frame: dict = {}
    for r in got:
        by_frame.setdefault(r["sample_id"], []).append(r)
    errors = [rs for rs in by_frame.values() if rs[0]["error"] == 1]
    assert len(errors) > 100
    for rs in by_frame.values():
        assert rs[0]["task"] == 1 and len({r["split"] for r in rs}) == 1  # a frame's rows share its split
        assert len({(r["error"], r["error_rule"]) for r in rs}) == 1  # ... and its error data
        extra = [r["task"] for r in rs[1:]]
        assert len(extra) == (1 if rs[0]["error"] else len(extra)) and len(extra) <= 1
    share2 = sum(rs[1]["task"] == 2 for rs in errors) / len(errors)
    assert 0.1 < share2 < 0.3
    info = open_corpus(tasks_corpus)
    counts = Counter(str(r["task"]) for r in got)
    assert info.task_counts == dict(counts)
    assert info.error_data["error_frames"] == len(errors) == info.error_data["error_rows"]
    assert info.error_data["sources"][0]["checkpoint_sha256"] == FAKE_CHECKPOINT["checkpoint_sha256"]
    assert info.error_data["rule"] == {"pedal": 0.2, "steer": 0.1, "waypoint_m": 1.0, "target_share": None,
                                       "infraction": True}
    card = (tasks_corpus / "README.md").read_text()
    assert "## Tasks 2 and 3" in card and "probability 0.2" in card and "share of the" in card
    assert f"disagree by more than {REQUERY_DISAGREEMENT}" in card


def test_every_task_2_and_3_target_parses_back_to_the_expert_action(tasks_corpus):
    checked = Counter()
    for r in rows(tasks_corpus, ["task", "target", "waypoints", "steer", "throttle", "brake"]):
        said = codec.parse(r["target"])
        assert not said.missing and not said.problems, r["target"]
        assert said.waypoints == [tuple(codec.rounded("waypoint", v) for v in p) for p in r["waypoints"]]
        assert (said.steer, said.throttle, said.brake) == tuple(codec.rounded("control", r[k])
                                                                for k in ("steer", "throttle", "brake"))
        checked[r["task"]] += 1
    assert checked[2] > 10 and checked[3] > 50


def test_a_task_prompt_holds_the_proposal_and_never_the_expert_action(tasks_corpus):
    for r in rows(tasks_corpus, ["task", "prompt", "proposal", "waypoints", "steer", "throttle", "brake",
                                 "prev_steer", "prev_throttle", "prev_brake"]):
        if r["task"] == 1:
            continue
        p = proposal_of(r)
        read = codec.parse(r["prompt"])
        assert read.waypoints == [tuple(codec.rounded("waypoint", v) for v in xy) for xy in p.waypoints]
        assert (read.steer, read.throttle, read.brake) == tuple(codec.rounded("control", v)
                                                                for v in (p.steer, p.throttle, p.brake))
        label = codec.controls(r["steer"], r["throttle"], r["brake"])
        allowed = {codec.controls(p.steer, p.throttle, p.brake), codec.controls(p.pid_steer, p.pid_throttle,
                                                                                p.pid_brake),
                   codec.controls(r["prev_steer"], r["prev_throttle"], r["prev_brake"])}
        assert label not in r["prompt"] or label in allowed  # the label only where an input happens to equal it
        if codec.waypoints(r["waypoints"]) in r["prompt"]:
            assert codec.waypoints(r["waypoints"]) == codec.waypoints(p.waypoints)
        if r["task"] == 2:
            assert codec.number(p.disagreement, codec.control_decimals) in r["prompt"]
            assert p.disagreement > REQUERY_DISAGREEMENT  # where the lm agent would re-query


def test_a_correction_says_what_is_wrong_from_the_frames_facts(tasks_corpus, facts_by_id):
    kinds, keeps = Counter(), 0
    for r in rows(tasks_corpus, ["sample_id", "task", "target", "error_rule", "proposal"]):
        if r["task"] != 3:
            continue
        facts = facts_by_id[r["sample_id"]]
        text = Rendered("", "", r["target"], {}, {}, {})
        problems = [(c, p) for c, p in consistency(facts, text, codec, 3, proposal_of(r), r["error_rule"]) if p]
        assert not problems, (r["sample_id"], r["target"], problems)
        first = r["target"].split("\n")[0]
        if not r["error_rule"]:
            keeps += 1
            continue
        for part in r["error_rule"].split(","):
            kinds[part] += 1
        if "pedal" in r["error_rule"]:  # the right action is named with the reason the frame gives
            from promptdrive.descriptor.language import reason_text

            assert f"I should be {reason_text(facts, codec)}" in first
    assert keeps > 5 and kinds["pedal"] > 10 and kinds["steer"] > 10 and kinds["waypoint"] > 10


def test_a_rebuild_is_byte_identical_with_any_number_of_workers(mined, tasks_corpus, tmp_path):
    out = tmp_path / "again"
    info = describe_run(mined / "run", out, quiet=True, workers=1, sampling=Sampling(
        mix=TaskMix((1, 2, 3), keep_share=0.3), errors=(mined / "mined-faulty",)))
    assert [s["sha256"] for s in info.shards] == [s["sha256"] for s in open_corpus(tasks_corpus).shards]
    assert json.loads((out / "info.json").read_text())["task_counts"] == open_corpus(tasks_corpus).task_counts


def test_bad_task_flags_exit_2_naming_the_flag(mined, tmp_path, capsys):
    import shutil

    import pyarrow.parquet as pq

    run, faulty_dir = str(mined / "run"), str(mined / "mined-faulty")
    cut = tmp_path / "mined-cut"  # the mined rows cut short after mining: mined.json records more
    shutil.copytree(faulty_dir, cut)
    pq.write_table(pq.read_table(cut / "mined.parquet").slice(0, 100), cut / "mined.parquet")
    cases = [
        (["--tasks", "1,2,3", "--errors", str(cut)], "holds 100 rows, mined.json records"),
        (["--tasks", "1,2,3"], "give --errors MINED"),
        (["--tasks", "2,3", "--errors", faulty_dir], "--tasks 2,3: expected 1"),
        (["--errors", faulty_dir], "--errors without tasks 2 or 3"),
        (["--tasks", "1,3", "--errors", str(mined / "c1")], "not a pd-mine folder"),
        (["--tasks", "1,2,3", "--errors", faulty_dir, "--mix", "task2=0.5,task3=0.6"], "must sum to 1"),
        (["--tasks", "1,2,3", "--errors", faulty_dir, "--keep-share", "2"], "--keep-share 2.0: must be in [0, 1]"),
        (["--tasks", "1,2,3", "--errors", faulty_dir, "--error-rule", "pedals=1"], "unknown field 'pedals'"),
        (["--tasks", "one"], "--tasks one: expected task numbers"),
    ]
    for flags, message in cases:
        out = tmp_path / "x"
        assert pd_describe([run, "--out", str(out), "--quiet", *flags]) == 2, flags
        assert message in capsys.readouterr().err, flags
        assert not out.exists()


def test_a_template_folder_without_the_task_templates_builds_task_1_only(mined, tmp_path, capsys):
    import shutil

    from promptdrive.descriptor.render import DEFAULT_DIR

    folder = tmp_path / "templates"
    folder.mkdir()
    for name in ("system", "prompt", "target"):
        shutil.copy(DEFAULT_DIR / f"{name}.j2", folder)
    out = tmp_path / "c"
    assert pd_describe([str(mined / "run"), "--out", str(out), "--templates", str(folder), "--tasks", "1,2,3",
                        "--errors", str(mined / "mined-faulty"), "--quiet"]) == 2
    assert "tasks 2 and 3 need requery.j2, correction.j2, correction_target.j2" in capsys.readouterr().err
    assert pd_describe([str(mined / "run"), "--out", str(out), "--templates", str(folder), "--quiet"]) == 0
    assert set(open_corpus(out).task_counts) == {"1"}


def test_mining_a_tasks_corpus_sees_each_frame_once(tasks_corpus, tmp_path):
    meta = mine(tasks_corpus, tmp_path / "m", perfect, quiet=True)
    assert meta["rows"] == int(open_corpus(tasks_corpus).task_counts["1"])


def test_with_one_error_task_every_error_frame_gets_its_row(mined, tmp_path):
    out = tmp_path / "c13"
    assert pd_describe([str(mined / "run"), "--out", str(out), "--tasks", "1,3", "--errors",
                        str(mined / "mined-faulty"), "--keep-share", "0", "--quiet"]) == 0
    info = open_corpus(out)
    assert info.error_data["error_rows"] == info.error_data["error_frames"] == int(info.task_counts["3"]) > 100


def test_error_data_of_another_run_is_refused(mined, tmp_path, capsys):
    other = tmp_path / "other"
    collect(CollectConfig(routes=1, towns=["grid-small-v1"], route_length=100.0, seed=9), other / "elsewhere", 1,
            quiet=True)
    assert pd_describe([str(other / "elsewhere"), "--out", str(tmp_path / "c"), "--tasks", "1,2,3", "--errors",
                        str(mined / "mined-faulty"), "--quiet"]) == 2
    assert "none of its sample ids is a frame of" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_a_proposal_pressing_both_pedals_is_said_so_and_the_pedal_further_off_is_named(facts_by_id):
    from promptdrive.descriptor.language import proposal_faults
    from promptdrive.descriptor.lint import correction_checks

    driving = next(f for f in facts_by_id.values() if f.action == "accelerate" and f.throttle > 0.3)
    braking = next(f for f in facts_by_id.values() if f.action == "brake" and f.brake > 0.1)
    cases = [(driving, Proposal.of(driving.waypoints, driving.steer, 0.30, 0.01, 0, 0, 0), "presses the throttle"),
             (braking, Proposal.of(braking.waypoints, braking.steer, 0.0, min(1.0, braking.brake + 0.4), 0, 0, 0),
              "it brakes too hard")]
    for facts, proposal, said in cases:
        faults = proposal_faults(facts, proposal, "pedal", codec)
        assert len(faults) == 1 and said in faults[0], faults
        target = "Correction: " + "; ".join(faults) + ".\nAction: " + codec.waypoints(facts.waypoints) + "; " + \
            codec.controls(facts.steer, facts.throttle, facts.brake) + "."
        assert not [p for _, p in correction_checks(facts, target, proposal, "pedal", codec) if p]
