"""Shared fixtures: real SUMO towns (cached per session), real backends, small runs."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Towns are generated into the user's cache unless the caller chose one (CI does).
os.environ.setdefault("PROMPTDRIVE_CACHE", str(Path.home() / ".cache" / "promptdrive"))
# One math thread per process, set before torch is imported: the suite's workers and torchrun ranks would
# oversubscribe the cores, and the trained-model tests' numbers depend on the thread count (summation order).
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session")
def sumo_backend():
    from promptdrive.collector.backends.sumo import SumoBackend

    backend = SumoBackend()
    yield backend
    backend.close()


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory):
    """A 2-route SUMO run (grid-small-v1, 100 m, seed 3) in `run/` and its task-1 corpus in `corpus/`: what the
    trained-model tests of the evaluator and the miners share (read it, write beside it only under new names)."""
    from promptdrive.collector.collect import collect
    from promptdrive.collector.config import CollectConfig
    from promptdrive.descriptor.pd_describe import main as describe

    root = tmp_path_factory.mktemp("tiny")
    collect(CollectConfig(routes=2, towns=["grid-small-v1"], route_length=100.0, seed=3), root / "run", 1, quiet=True)
    assert describe([str(root / "run"), "--out", str(root / "corpus"), "--quiet", "--workers", "1"]) == 0
    return root


@pytest.fixture(scope="session")
def tiny_driver(tiny_corpus):
    """A pd-train driver checkpoint trained 3 steps on the tiny corpus."""
    pytest.importorskip("torch")
    from promptdrive.trainer.pd_train import main as train

    assert train(["driver", "--data", str(tiny_corpus / "corpus"), "--out", str(tiny_corpus / "driver"), "--steps",
                  "3", "--quiet", "--workers", "0"]) == 0
    return tiny_corpus / "driver"


@pytest.fixture(scope="session")
def grid_town():
    from promptdrive.collector.towns import TOWNS

    return TOWNS["grid-v1"]


def drive_loop(backend, town, route, seed, act, density="low", script=None, max_ticks=20 * 300, mu=None,
               on_tick=None):
    """Drive `route` with `act(ego, actors, states) -> Control`, judged by a real InfractionMonitor.

    `script(backend)` runs after the start and after every tick, before anyone looks at the world (to stage an
    event); `on_tick(backend, ego)` after every tick, to watch. `mu`: the road's friction (dry by default).
    Returns (monitor, ego trajectory)."""
    from promptdrive.collector.infractions import InfractionMonitor
    from promptdrive.collector.vehicle_model import MU_DRY, BicycleModel

    ego = backend.start_route(town, route, seed, density)
    if script is not None:
        script(backend)
    monitor = InfractionMonitor(route, backend.roadmap(town))
    model = BicycleModel(dt=backend.dt, mu=MU_DRY if mu is None else mu)
    actors, states = backend.actors(ego), backend.signal_states(route, 0.0)
    poses = [ego]
    for _ in range(max_ticks):
        if monitor.done:
            break
        ego = model.step(ego, act(ego, actors, states))
        backend.step(ego)
        if script is not None:
            script(backend)
        actors, states = backend.actors(ego), backend.signal_states(route, monitor.tracker.s)
        monitor.update(backend.time, ego, actors, states)
        poses.append(ego)
        if on_tick is not None:
            on_tick(backend, ego)
    return monitor, poses


@pytest.fixture(scope="session")
def crossing_evals(tmp_path_factory):
    """Two evaluations (2 seeds) of two short routes crowded with crossings, one through all-way stops, one through
    traffic lights: the expert (no sensors), which stops for every crossing, and `eval_agents:NeverBrakes` (camera
    and LiDAR recorded), which follows the route through everything."""
    from promptdrive.evaluator.agents import AgentSpec
    from promptdrive.evaluator.benchmarks import Benchmark, _routes
    from promptdrive.evaluator.run import evaluate

    bench = Benchmark("crossings", 1, "test: crossings every 80 m", _routes("crossings", [
        ("grid-small-v1", 250.0, "low", "clear_noon"), ("grid-v1", 250.0, "low", "clear_noon")]),
        scenarios="pedestrian_crossing=12,cyclist_crossing=6")
    root = tmp_path_factory.mktemp("crossings")
    evaluate(bench, AgentSpec("expert"), [0, 1], root / "expert", sensors="none", quiet=True)
    evaluate(bench, AgentSpec("eval_agents:NeverBrakes"), [0, 1], root / "never-brakes", sensors="all", quiet=True)
    return root / "expert", root / "never-brakes"
