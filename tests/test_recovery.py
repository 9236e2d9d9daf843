"""Recovery data (pd-collect --perturb, collector/perturbation.py) on real SUMO routes: perturbed frames are marked
and keep the expert's labels, the same seed gives the same logs, the monitor's accounting, and the corpus column."""

import json

import pyarrow.dataset as pads
import pytest
from mcap.reader import make_reader

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig, ConfigError
from promptdrive.collector.logformat import RECOVERY_LABELS, TOPIC_EXPERT
from promptdrive.collector.perturbation import episode_at, plan_episodes
from promptdrive.collector.reader import RouteLog

CONFIG = CollectConfig(routes=2, towns=["grid-small-v1", "grid-v1"], route_length=200.0, seed=4, sensors="none",
                       perturb=0.5, start_offset=1.0)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("recovery") / "run"
    collect(CONFIG, out, 2, quiet=True)
    return out


def logs(run):
    return sorted((run / "routes").glob("*.mcap"))


def test_the_plan_covers_the_share_and_is_seeded():
    episodes = plan_episodes(7, 0.3, 600.0)
    covered = sum(e.end - e.start for e in episodes)
    assert 0.2 * 600 < covered < 0.4 * 600
    assert all(0.5 <= e.end - e.start <= 2.0 and e.start >= 4.0 for e in episodes)
    assert plan_episodes(7, 0.3, 600.0) == episodes and plan_episodes(8, 0.3, 600.0) != episodes
    assert plan_episodes(7, 0.0, 600.0) == []


def test_perturbed_frames_are_marked_and_carry_the_experts_labels(run):
    from promptdrive.collector.perturbation import MOVING_SPEED, Episode, perturbed
    from promptdrive.collector.world import Control

    marked = 0
    for path in logs(run):
        log = RouteLog(path)
        assert log.labels == {"kind": RECOVERY_LABELS, "waypoints": "expert_rollout"}
        with open(path, "rb") as f:
            decisions = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_EXPERT])]
        episodes = [Episode(*e) for e in log.episodes]
        assert episodes and abs(log.perturbation["start_offset_m"]) <= 1.0
        for frame, decision in zip(log.frames(sensors=False), decisions):
            label = [frame.ego.steer, frame.ego.throttle, frame.ego.brake]
            # The label is the expert's control at the state reached, never the perturbed one applied.
            assert label == pytest.approx(decision["control"], abs=1e-5)
            episode = episode_at(episodes, frame.time)
            if frame.perturbed:
                applied = log.perturbed_frames[frame.index]
                want = perturbed(Control(*decision["control"]), episode, frame.ego.speed)
                assert applied == pytest.approx([want.steer, want.throttle, want.brake], abs=2e-3)
                assert applied != pytest.approx(label, abs=1e-3)
            elif episode is not None:  # inside an episode the car that stands gets the expert's control
                assert frame.ego.speed < MOVING_SPEED + 0.05
        marked += sum(f.perturbed for f in log.frames(sensors=False))
    assert marked > 10


def test_the_same_seed_gives_the_same_logs(run, tmp_path):
    again = tmp_path / "run"  # the run name is in every log
    collect(CONFIG, again, 1, quiet=True)
    for a, b in zip(logs(run), logs(again)):
        assert a.read_bytes() == b.read_bytes()


def test_the_monitor_says_which_infractions_fell_inside_perturbations(run):
    import pyarrow.parquet as pq

    from promptdrive.collector.perturbation import Episode

    index = {r["route"]: r for r in pq.read_table(run / "routes.parquet").to_pylist()}
    perturbed_kinds = 0
    for path in logs(run):
        log = RouteLog(path)
        episodes = [Episode(*e) for e in log.episodes]
        planned = [e.to_list() for e in plan_episodes(int(log.metadata["seed"]), CONFIG.perturb, 600.0)]
        assert planned[:len(episodes)] == log.perturbation["episodes"]  # the logged plan is the seeded one
        infractions = [i for f in log.frames(sensors=False) for i in f.infractions]
        inside = [i["kind"] for i in infractions if episode_at(episodes, float(i["time"]) - 0.05) is not None
                  or episode_at(episodes, float(i["time"])) is not None]
        kinds = log.perturbation["infractions"]
        assert all(kinds.count(k) <= inside.count(k) for k in set(kinds))  # each of them in an episode
        assert index[int(log.metadata["route"])]["perturbed_infractions"] == len(kinds)
        perturbed_kinds += len(kinds)
    assert perturbed_kinds > 0  # the check saw infractions of a perturbed car


def test_an_unperturbed_config_keeps_its_hash_and_bad_values_are_refused():
    plain = CollectConfig(routes=2, seed=4)
    assert "perturb" not in plain.to_dict() and "start_offset" not in plain.to_dict()
    assert CollectConfig(routes=2, seed=4, perturb=0.2).digest != plain.digest
    with pytest.raises(ConfigError, match=r"--perturb must be a share of the route's time in \[0, 0.5\]"):
        CollectConfig(perturb=0.9)
    with pytest.raises(ConfigError, match=r"--start-offset must be in \[0, 1.5\] m"):
        CollectConfig(start_offset=-1.0)


def test_the_corpus_marks_perturbed_frames_and_can_drop_them(run, tmp_path):
    from promptdrive.datasets.format import open_corpus
    from promptdrive.descriptor.pd_describe import main as describe

    assert describe([str(run), "--out", str(tmp_path / "keep"), "--quiet", "--workers", "1"]) == 0
    assert describe([str(run), "--out", str(tmp_path / "drop"), "--quiet", "--workers", "1", "--perturbed",
                     "drop"]) == 0
    kept = pads.dataset(tmp_path / "keep" / "data").to_table(columns=["perturbed"]).column("perturbed").to_pylist()
    dropped = pads.dataset(tmp_path / "drop" / "data").to_table(columns=["perturbed"]).column("perturbed").to_pylist()
    marked = sum(f.perturbed for p in logs(run) for f in RouteLog(p).frames(sensors=False))
    assert sum(kept) == marked > 0 and not any(dropped) and len(dropped) == len(kept) - marked
    info = open_corpus(tmp_path / "drop")
    assert info.perturbed == "drop" and info.perturbed_frames == marked
    assert describe([str(run), "--out", str(tmp_path / "x"), "--perturbed", "maybe"]) == 2
