"""A real two-node Ray cluster on this machine (docs/scaling.md, "On a cluster"): a head and a second node started
as separate `ray start` processes, each with a resource of its own; pd-collect, pd-describe and pd-eval run on it
through --ray-address, their jobs land on both nodes and their outputs are byte-identical to the local pool's; a
node killed mid-run loses no finished route and the run completes on the node left."""

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytest.importorskip("ray")

RAY = str(Path(sys.executable).with_name("ray"))
COLLECT = ["--towns", "grid-small-v1", "--route-length", "100", "--seed", "7", "--quiet"]
ENV = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
ENV.pop("RAY_ADDRESS", None)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node(args: list[str]) -> subprocess.Popen:
    """`ray start ... --block` in a process group of its own: killing the group kills that node's raylet and
    workers, and nothing else of Ray's on the machine."""
    return subprocess.Popen([RAY, "start", "--block", "--disable-usage-stats", *args], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def _alive_nodes(address: str) -> int:
    done = subprocess.run([RAY, "status", "--address", address], env=ENV, capture_output=True, text=True,
                          timeout=60)
    active = done.stdout.split("Active:")[-1].split("Pending:")[0] if "Active:" in done.stdout else ""
    return sum(1 for line in active.splitlines() if line.strip().startswith("1 node_"))


def _wait_nodes(address: str, n: int, timeout: float = 90) -> None:
    deadline = time.monotonic() + timeout
    while _alive_nodes(address) != n:
        assert time.monotonic() < deadline, f"the cluster at {address} did not reach {n} nodes"
        time.sleep(1)


def _stop(node: subprocess.Popen) -> None:
    if node.poll() is None:
        os.killpg(node.pid, signal.SIGKILL)
        node.wait()


@pytest.fixture(scope="module")
def cluster():
    """A head (1 CPU, resource head_node) and a second node (1 CPU, resource second_node), for the module: the
    test that kills the second node comes last."""
    port = _free_port()
    address = f"127.0.0.1:{port}"
    head = _node(["--head", "--port", str(port), "--num-cpus", "1", "--resources", '{"head_node": 1}',
                  "--include-dashboard", "false"])
    second = None
    try:
        _wait_nodes(address, 1)
        second = _node(["--address", address, "--num-cpus", "1", "--resources", '{"second_node": 1}'])
        _wait_nodes(address, 2)
        yield address, second
    finally:
        for node in (second, head):
            if node is not None:
                _stop(node)
        # A head killed leaves its address where `--ray-address auto` looks (tests/test_ray.py expects none).
        current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if current.is_file() and current.read_text().strip().endswith(f":{port}"):
            current.unlink()


def _cli(module: str, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, "-m", module, *args], env=ENV, capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, done.stderr
    return done


def _index(run: Path) -> list[dict]:
    rows = pq.read_table(run / "routes.parquet").to_pylist()
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def _logs(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.glob("*.mcap"))}


def test_collect_describe_and_eval_on_two_nodes_match_the_local_pool(cluster, tmp_path):
    address, _ = cluster
    pool, on_cluster = tmp_path / "pool" / "run", tmp_path / "cluster" / "run"
    _cli("promptdrive.collector.pd_collect", "--routes", "4", "--workers", "2", "--out", str(pool), *COLLECT)
    done = _cli("promptdrive.collector.pd_collect", "--routes", "4", "--engine", "ray", "--ray-address", address,
                "--out", str(on_cluster), *COLLECT)
    assert "ray: 4 jobs ran on 2 nodes" in done.stderr  # both nodes took routes
    assert _logs(on_cluster / "routes") == _logs(pool / "routes") and _index(on_cluster) == _index(pool)

    corpora = {}
    for name, run, engine in (("pool", pool, []), ("cluster", on_cluster, ["--engine", "ray", "--ray-address",
                                                                            address])):
        corpora[name] = run.parent / "corpus"
        done = _cli("promptdrive.descriptor.pd_describe", str(run), "--out", str(corpora[name]), "--workers", "2",
                    "--quiet", *engine)
        if engine:
            assert "ray: 4 jobs ran on 2 nodes" in done.stderr
    shards = sorted(p.relative_to(corpora["pool"]) for p in corpora["pool"].glob("data/*.parquet"))
    assert shards and all((corpora["pool"] / s).read_bytes() == (corpora["cluster"] / s).read_bytes() for s in shards)

    evals = {}
    for name, engine in (("pool", []), ("cluster", ["--engine", "ray", "--ray-address", address])):
        evals[name] = tmp_path / name / "eval"
        done = _cli("promptdrive.evaluator.pd_eval", "run", "--agent", "expert", "--bench", "smoke", "--seeds", "1",
                    "--limit", "2", "--sensors", "none", "--workers", "2", "--out", str(evals[name]), "--quiet",
                    *engine)
        if engine:
            assert "ray: 2 jobs ran on 2 nodes" in done.stderr
    results = {name: json.loads((folder / "results.json").read_text()) for name, folder in evals.items()}
    scores = {name: sorted((r["route_id"], r["scores"]["score_composed"], r["log_sha256"])
                           for r in res["_checkpoint"]["records"]) for name, res in results.items()}
    assert scores["cluster"] == scores["pool"]  # the same logs too: a log names its run, and both are "eval"


@pytest.mark.slow
def test_a_node_killed_mid_run_loses_no_finished_route_and_the_run_completes(cluster, tmp_path):
    address, second = cluster
    pool, on_cluster = tmp_path / "pool" / "run", tmp_path / "cluster" / "run"
    _cli("promptdrive.collector.pd_collect", "--routes", "4", "--workers", "2", "--out", str(pool), *COLLECT)
    child = subprocess.Popen([sys.executable, "-m", "promptdrive.collector.pd_collect", "--routes", "4", "--engine",
                              "ray", "--ray-address", address, "--out", str(on_cluster), *COLLECT], env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not list((on_cluster / "routes").glob("*.json")):  # a route finished: kill the second node mid-run
        assert time.monotonic() < deadline and child.poll() is None, "no route finished"
        time.sleep(0.2)
    finished_before = {p.name: p.read_bytes() for p in (on_cluster / "routes").glob("*.json")}
    _stop(second)
    out, err = child.communicate(timeout=600)
    assert child.returncode == 0, err
    assert "(4 ok of 4 routes)" in out
    rows = {p.name: p.read_bytes() for p in (on_cluster / "routes").glob("*.json")}
    assert all(rows[name] == row for name, row in finished_before.items())  # nothing finished was lost or redone
    assert _logs(on_cluster / "routes") == _logs(pool / "routes") and _index(on_cluster) == _index(pool)
    assert not list((on_cluster / "routes").glob("*.tmp-*"))  # nothing of the killed node's half-written logs
