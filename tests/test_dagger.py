"""Closed-loop (DAgger) mining on real routes: frames labelled with what the expert would do where another agent
drives, the expert's rollout against its own driving, the mixing, the mined table and its corpus."""

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from promptdrive.collector.backends.sumo import SumoBackend
from promptdrive.collector.config import CollectConfig, RouteSpec
from promptdrive.collector.logformat import TOPIC_AGENT, TOPIC_EXPERT
from promptdrive.collector.reader import RouteLog
from promptdrive.collector.runner import run_route

from eval_agents import Rammer, StopsForever

SPEC = RouteSpec(index=0, simulator="sumo", town="grid-v1", seed=5, length_m=150.0, density="low",
                 weather="clear_noon")
CONFIG = CollectConfig(routes=1, towns=["grid-v1"], seed=5, sensors="none", scenarios="none")


def messages(path, topic):
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


@pytest.fixture(scope="module")
def backend():
    b = SumoBackend()
    yield b
    b.close()


def test_where_the_agent_drives_the_frames_hold_the_experts_control(backend, tmp_path):
    log = tmp_path / "a.mcap"
    run_route(backend, SPEC, CONFIG, "dagger", log, agent=StopsForever(), agent_hz=10, dagger_beta=0.0)
    frames = list(RouteLog(log).frames(sensors=False))
    expert = messages(log, TOPIC_EXPERT)
    agent = messages(log, TOPIC_AGENT)
    assert RouteLog(log).labels == {"kind": "dagger", "beta": 0.0, "waypoints": "expert_rollout"}
    moving = 0  # StopsForever brakes at every call: only the labels can say "drive off"
    for frame, decision, answer in zip(frames, expert, agent):
        assert [frame.ego.steer, frame.ego.throttle, frame.ego.brake] == pytest.approx(decision["control"], abs=1e-5)
        assert answer["brake"] == 1.0  # the agent braked and drove: the car never moved
        assert frame.ego.speed < 0.1
        moving += frame.ego.throttle > 0 and frame.waypoints[3][0] > 1.0  # the expert would drive off
    assert moving >= len(frames) - 2  # every frame teaches driving off, not the agent's standing still


def test_the_frames_before_a_collision_are_marked(backend, tmp_path):
    # The mined rows' infraction part: the log's own kinds (collision_vehicle), not the leaderboard's names.
    from promptdrive.evaluator.dagger import BEFORE_INFRACTION_S, mined_table

    spec = RouteSpec(index=0, simulator="sumo", town="grid-v1", seed=10, length_m=300.0, density="low",
                     weather="clear_noon")
    config = CollectConfig(routes=1, towns=["grid-v1"], seed=10, sensors="none", scenarios="parked_vehicle=10")
    log = tmp_path / "ram.mcap"
    run_route(backend, spec, config, "dagger", log, agent=Rammer(), agent_hz=10, dagger_beta=0.0)
    frames = list(RouteLog(log).frames(sensors=False))
    hits = [i["time"] for f in frames for i in f.infractions]
    assert [i["kind"] for f in frames for i in f.infractions] == ["collision_vehicle"], hits
    table = mined_table([log])
    times = {f"dagger/00000/{f.index:05d}": f.time for f in frames}
    marked = {times[sid] for sid, m in zip(table.column("sample_id").to_pylist(),
                                           table.column("before_infraction").to_pylist()) if m}
    want = {t for t in times.values() if 0.0 <= hits[0] - t <= BEFORE_INFRACTION_S}
    assert len(want) >= 4 and marked == want  # 2 s of 2 Hz frames up to the collision, and nothing else


def test_an_evaluation_of_another_agent_is_not_described_into_a_corpus(backend, tmp_path, capsys):
    from promptdrive.descriptor.pd_describe import main as describe

    (tmp_path / "eval" / "logs").mkdir(parents=True)
    run_route(backend, SPEC, CONFIG, "eval", tmp_path / "eval" / "logs" / "a.mcap", agent=StopsForever(), agent_hz=10)
    assert describe([str(tmp_path / "eval"), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "only the logs of pd-mine --closed-loop (DAgger)" in capsys.readouterr().err


def test_the_experts_rollout_follows_where_the_expert_drives(backend, tmp_path):
    """beta near 1: the expert drives, so its rollout from each frame should be the path the car then took."""
    log = tmp_path / "b.mcap"
    run_route(backend, SPEC, CONFIG, "dagger", log, agent=StopsForever(), agent_hz=10, dagger_beta=0.999999)
    from promptdrive.collector.labels import future_waypoints

    frames = list(RouteLog(log).frames(sensors=False))
    trajectory = [(f.ego.x, f.ego.y, f.ego.yaw) for f in frames]  # at 2 Hz; the waypoints are 0.5 s apart
    errors = []
    for k, frame in enumerate(frames[:-4]):
        driven, _ = future_waypoints(trajectory, k, 1)
        errors.append(np.abs(np.array(frame.waypoints) - np.array(driven)).max())
    assert len(errors) > 20 and np.median(errors) < 0.3 and np.mean(np.array(errors) < 1.0) > 0.9


def test_the_mixing_is_the_share_beta_of_the_calls_and_the_same_every_run(backend, tmp_path):
    from promptdrive.common.hashing import uniform_of

    share = np.mean([uniform_of("dagger", 5, 0, t) < 0.3 for t in range(4000)])
    assert abs(share - 0.3) < 0.03
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for log in (a, b):
        run_route(backend, SPEC, CONFIG, "dagger", log, agent=StopsForever(), agent_hz=10, dagger_beta=0.5)
    runs = [[(f.ego.x, f.ego.y, f.ego.speed, f.ego.throttle, f.waypoints) for f in RouteLog(p).frames(sensors=False)]
            for p in (a, b)]
    assert runs[0] == runs[1]  # the same draws, the same drive (the logs differ only in the agent's latency)
    speeds = [f.ego.speed for f in RouteLog(a).frames(sensors=False)]
    assert max(speeds) > 1.0  # the expert's half of the calls moves the car the agent would keep standing


@pytest.mark.slow
def test_closed_loop_mining_writes_error_data_that_describes_into_tasks(tiny_driver, tmp_path, capsys):
    torch = pytest.importorskip("torch")  # noqa: F841
    from dataclasses import replace

    from promptdrive.datasets.format import open_corpus
    from promptdrive.descriptor.pd_describe import main as describe
    from promptdrive.evaluator.benchmarks import BENCHMARKS
    from promptdrive.evaluator.dagger import mine_closed_loop
    from promptdrive.datasets.mined import read_mined
    from promptdrive.evaluator.pd_mine import main as pd_mine

    ck = str(tiny_driver)
    bench = BENCHMARKS["smoke"]
    bench = replace(bench, routes=bench.routes[:1])
    meta = mine_closed_loop(bench, ck, tmp_path / "m", [0], beta=0.5, agent_hz=5, quiet=True)
    info, table = read_mined(tmp_path / "m")
    assert info["kind"] == "closed-loop" and table.num_rows == meta["rows"] > 10
    assert meta["before_infraction"] == int(np.sum(table.column("before_infraction")))
    assert describe([str(tmp_path / "m" / "eval"), "--out", str(tmp_path / "c3"), "--tasks", "1,2,3", "--errors",
                     str(tmp_path / "m"), "--quiet", "--workers", "1"]) == 0
    c3 = open_corpus(tmp_path / "c3")
    assert c3.error_data["frames"] == table.num_rows and int(c3.task_counts["1"]) >= table.num_rows
    again = mine_closed_loop(bench, ck, tmp_path / "m", [0], beta=0.5, agent_hz=5, quiet=True)
    assert again["rows"] == meta["rows"]  # the same command resumes (here: nothing left to drive)
    from promptdrive.common.outputs import OutputRefused

    key, results = tmp_path / "m" / "closed-loop.json", tmp_path / "m" / "eval" / "results.json"
    kept = key.read_bytes(), results.read_bytes()
    with pytest.raises(OutputRefused, match=r"other settings \(beta differ\)"):
        mine_closed_loop(bench, ck, tmp_path / "m", [0], beta=0.3, agent_hz=5, quiet=True)
    assert (key.read_bytes(), results.read_bytes()) == kept  # refused before anything was rewritten
    assert pd_mine(["--closed-loop", "--ckpt", ck, "--out", str(tmp_path / "x"),
                    "--beta", "1.5"]) == 2
    assert "--beta 1.5: must be in [0, 1)" in capsys.readouterr().err
    assert pd_mine(["--closed-loop", "--ckpt", ck, "--out", str(tmp_path / "x"), "--agent", "lm"]) == 2
    assert "--agent 'lm': expected one of driver, driver+guard" in capsys.readouterr().err
    # The guarded driver mines the states it reaches; its logs name it, and the mined table reads them alike.
    guarded = mine_closed_loop(bench, ck, tmp_path / "g", [0], beta=0.5, agent_hz=5, quiet=True, agent="driver+guard")
    assert guarded["agent"] == "driver+guard" and guarded["rows"] > 10
    assert json.loads((tmp_path / "g" / "closed-loop.json").read_text())["agent"] == "driver+guard"
    assert json.loads((tmp_path / "m" / "closed-loop.json").read_text()).keys() == {
        "checkpoint", "benchmark", "seeds", "beta", "agent_hz"}  # the default agent's key stays as it was


@pytest.mark.slow
def test_the_dagger_loop_runs_its_iterations_and_resumes_after_a_kill(tiny_corpus, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "loop"
    argv = [sys.executable, "-m", "promptdrive.evaluator.dagger_loop", "--run", str(tiny_corpus / "run"), "--out",
            str(out), "--iterations", "1", "--bench", "smoke:1", "--eval-bench", "smoke:1", "--preset", "tiny",
            "--steps", "2", "--iteration-steps", "1", "--agent-hz", "2", "--workers", "1", "--quiet"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    loop = out / "loop.json"
    deadline = time.time() + 600
    while time.time() < deadline and "train-0" not in (json.loads(loop.read_text())["stages"]
                                                         if loop.is_file() else {}):
        time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)  # mid-way: the base driver trained, its evaluation under way
    proc.wait()
    before = json.loads(loop.read_text())["stages"]
    assert "train-0" in before and "mine-1" not in before
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    stages = json.loads(loop.read_text())["stages"]
    assert set(stages) == {"describe-0", "train-0", "eval-0", "mine-1", "aggregate-1", "describe-1", "train-1",
                           "eval-1"}
    assert all(stages[k] == v for k, v in before.items())  # what ended was not done again
    # The aggregate holds the run's logs and the iteration's closed-loop logs, which describe into its corpus.
    links = sorted(p.name for p in (out / "aggregate-1" / "routes").iterdir())
    assert links == sorted([p.name for p in (tiny_corpus / "run" / "routes").glob("*.mcap")]
                           + ["dagger1-RouteScenario_0_rep0.mcap"])
    from promptdrive.datasets.format import open_corpus

    rows0, rows1 = (sum(open_corpus(out / f"corpus-{i}").counts.values()) for i in (0, 1))
    assert rows1 > rows0
    state = json.loads((next((out / "driver-1").glob("step-*")) / "state.json").read_text())
    assert state["init_from"]["path"].startswith(str(out / "driver-0"))  # fine-tuned from the last driver
    table = (out / "dagger.md").read_text()
    assert "| 0 | — | 2 |" in table and "| 1 | 0.5 | 3 |" in table and (out / "dagger.png").stat().st_size > 1000
    again = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and json.loads(loop.read_text())["stages"] == stages  # nothing left to do
    other = subprocess.run([*argv, "--beta", "0.3"], env=env, capture_output=True, text=True, timeout=300)
    assert other.returncode == 2 and "a loop of other settings (beta)" in other.stderr
