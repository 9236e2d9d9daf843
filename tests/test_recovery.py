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
                       perturb=0.3, start_offset=1.0)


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
    marked = 0
    for path in logs(run):
        log = RouteLog(path)
        assert log.labels == {"kind": RECOVERY_LABELS, "waypoints": "expert_rollout"}
        with open(path, "rb") as f:
            decisions = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[TOPIC_EXPERT])]
        frames = list(log.frames(sensors=False))
        episodes = log.episodes
        assert episodes and abs(log.perturbation["start_offset_m"]) <= 1.0
        applied_differs = 0
        for frame, nxt, decision in zip(frames, frames[1:], decisions):
            inside = any(s <= frame.time < e for s, e, *_ in episodes)
            assert frame.perturbed == inside
            # The label is the expert's control at the state reached, never the perturbed one applied.
            assert [frame.ego.steer, frame.ego.throttle, frame.ego.brake] == pytest.approx(decision["control"],
                                                                                          abs=1e-5)
            ahead = [e for e in episodes if e[0] <= nxt.time - 0.05 < e[1]]
            if ahead and nxt.ego.speed > 1.5:  # the tick before the next frame was perturbed, and the car moved
                applied_differs += abs(nxt.ego.prev_steer - decision_steer(decisions, nxt)) > 0.04
        marked += sum(f.perturbed for f in frames)
        assert applied_differs > 0  # the car did drive the perturbed control
    assert marked > 10


def decision_steer(decisions, frame):
    return decisions[frame.index]["control"][0]


def test_the_same_seed_gives_the_same_logs(run, tmp_path):
    again = tmp_path / "run"  # the run name is in every log
    collect(CONFIG, again, 1, quiet=True)
    for a, b in zip(logs(run), logs(again)):
        assert a.read_bytes() == b.read_bytes()


def test_the_monitor_says_which_infractions_fell_inside_perturbations(run):
    import pyarrow.parquet as pq

    index = {r["route"]: r for r in pq.read_table(run / "routes.parquet").to_pylist()}
    for path in logs(run):
        log = RouteLog(path)
        episodes = [e for e in plan_episodes(int(log.metadata["seed"]), CONFIG.perturb, 600.0)
                    if e.to_list() in log.perturbation["episodes"]]
        assert len(episodes) == len(log.episodes)  # the logged plan is the seeded one, as far as the route went
        kinds = [i["kind"] for f in log.frames(sensors=False) for i in f.infractions
                 if episode_at(episodes, float(i["time"])) is not None]
        assert log.perturbation["infractions"] == kinds
        assert index[int(log.metadata["route"])]["perturbed_infractions"] == len(kinds)


def test_an_unperturbed_config_keeps_its_hash_and_bad_values_are_refused():
    plain = CollectConfig(routes=2, seed=4)
    assert "perturb" not in plain.to_dict() and "start_offset" not in plain.to_dict()
    assert CollectConfig(routes=2, seed=4, perturb=0.2).digest != plain.digest
    with pytest.raises(ConfigError, match=r"--perturb must be a share of the route's time in \[0, 0.5\]"):
        CollectConfig(perturb=0.9)
    with pytest.raises(ConfigError, match=r"--start-offset must be in \[0, 2.0\] m"):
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
