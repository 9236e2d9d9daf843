"""Ability scores on scripted scenes with known outcomes, and the leaderboard's global record recomputed from the
records with the leaderboard's own rules (statistics_manager.py of leaderboard 2.x)."""

import json
import math
from pathlib import Path

import pytest

from promptdrive.collector.reader import RouteLog
from promptdrive.evaluator.abilities import junctions
from promptdrive.evaluator.pd_eval import main

def results(folder: Path) -> dict:
    return json.loads((folder / "results.json").read_text())


def test_an_agent_that_stops_for_crossings_passes_them_and_one_that_never_brakes_fails_them(crossing_evals):
    stops, never = (results(f)["_checkpoint"]["global_record"]["abilities"] for f in crossing_evals)
    for kind in ("pedestrian_crossing", "cyclist_crossing", "signalised_junction", "stop_sign_junction"):
        assert stops[kind]["encounters"] >= 1 and stops[kind]["rate"] == 1.0, (kind, stops)
        assert never[kind]["encounters"] == stops[kind]["encounters"]  # the same scenes met
    # It hits every pedestrian (a cyclist, faster, may clear its lane first) and runs every stop sign; a light it
    # meets green it passes, one red it runs.
    assert never["pedestrian_crossing"]["rate"] == 0.0
    assert never["stop_sign_junction"]["rate"] == 0.0 and 0.0 < never["signalised_junction"]["rate"] < 1.0
    for record in results(crossing_evals[1])["_checkpoint"]["records"]:
        for e in record["abilities"]:
            if e["passed"]:
                continue
            # What it failed by: it hit the crosser, ran the light or the stop sign.
            expected = {"pedestrian_crossing": "collision_pedestrian", "cyclist_crossing": "collision_vehicle",
                        "signalised_junction": "red_light", "stop_sign_junction": "stop_sign"}[e["kind"]]
            assert expected in e["infractions"] and e["start"] < e["end"]


def test_junction_kinds_follow_the_routes_signals(crossing_evals):
    for record in results(crossing_evals[0])["_checkpoint"]["records"]:
        log = RouteLog(crossing_evals[0] / record["log"])
        kinds = {k for k, _, _ in junctions(log)}
        signals = {s.kind for s in log.route.signals}
        assert ("signalised_junction" in kinds) == ("traffic_light" in signals)
        assert ("stop_sign_junction" in kinds) == ("stop_sign" in signals)
        for _, s_in, s_out in junctions(log):
            assert log.route.in_junction[int(s_in)] and log.route.in_junction[int(s_out)] and s_out > s_in


def test_the_table_prints_the_abilities(crossing_evals, capsys):
    assert main(["table", *map(str, crossing_evals)]) == 0
    out = capsys.readouterr().out
    assert "| method | pedestrian crossing | cyclist crossing |" in out
    rule = next(line for line in out.splitlines() if line.startswith("| eval_agents:NeverBrakes | 0/"))
    expert = next(line for line in out.splitlines() if line.startswith("| expert v") and "/" in line.split("|")[2])
    assert rule.count("(0 %)") == 2 and expert.count("(100 %)") == 4


def leaderboard_global(records: list[dict], total_routes: int) -> dict:
    """compute_global_statistics of the CARLA leaderboard 2.x, written again from its source: means over the
    planned routes (6 digits), std (n − 1) over the records (3 digits), infractions (every message one) per km of
    completed route, Σ route_length/1000 × score_route/100, at least 0.001 (3 digits)."""
    keys = ("score_route", "score_penalty", "score_composed")
    mean = {k: 0.0 for k in keys}
    for r in records:
        for k in keys:
            mean[k] += r["scores"][k] / total_routes
    mean = {k: round(v, 6) for k, v in mean.items()}
    if total_routes == 1:
        std = {k: 0 for k in keys}
    else:
        std = {k: round(math.sqrt(sum((r["scores"][k] - mean[k]) ** 2 for r in records) / (total_routes - 1)), 3)
               for k in keys}
    km = max(sum(r["meta"]["route_length"] / 1000 * r["scores"]["score_route"] / 100 for r in records), 0.001)
    names = records[0]["infractions"].keys()
    infractions = {k: round(sum(len(r["infractions"][k]) for r in records) / km, 3) for k in names}
    return {"scores_mean": mean, "scores_std_dev": std, "infractions": infractions}


@pytest.mark.parametrize("which", [0, 1])
def test_the_global_record_is_the_leaderboards(crossing_evals, which):
    data = results(crossing_evals[which])
    g, records = data["_checkpoint"]["global_record"], data["_checkpoint"]["records"]
    ours = leaderboard_global(records, data["_checkpoint"]["progress"][1])
    assert g["scores_mean"] == ours["scores_mean"] and g["scores_std_dev"] == ours["scores_std_dev"]
    assert {k: g["infractions"][k] for k in g["infractions"]} == {k: ours["infractions"][k] for k in g["infractions"]}
    assert any(v > 0 for v in g["infractions"].values()) or which == 0
    # Ours, named as such: the distance driven, and the std (n − 1) over the seeds' means.
    assert g["driven_km"] == pytest.approx(sum(r["driven_m"] for r in records) / 1000, abs=1e-3)
    per_seed = [[r["scores"]["score_composed"] for r in records if r["seed"] == s] for s in (0, 1)]
    means = [sum(p) / 2 for p in per_seed]  # two routes
    assert g["scores_std_dev_over_seeds"]["score_composed"] == round(abs(means[0] - means[1]) / math.sqrt(2), 3)
