"""Versioned benchmark definitions: fixed routes (town, route seed, length, density, weather), never drawn from the
routes pd-collect plans (their seeds come from another seed sequence). An evaluation seed changes the background
traffic only; the routes stay. Each definition has a checksum that the results record.

Version 2 plays the default scenario events on every route (version 1 had none: its results do not compare)."""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, replace

import numpy as np

from promptdrive.collector.backends.base import DENSITIES
from promptdrive.collector.config import RouteSpec
from promptdrive.collector.sensors.weather import PRESETS
from promptdrive.collector.towns import TOWNS, towns_of
from promptdrive.common.errors import BadValue
from promptdrive.common.hashing import json_digest

BENCH_SALT = 0x5EED_BE7C  # the seed sequence benchmark routes are drawn from (pd-collect's is [run seed, k])


@dataclass(frozen=True)
class Benchmark:
    name: str
    version: int
    description: str
    routes: tuple[RouteSpec, ...]
    scenarios: str = "default"  # the scenario events its routes play (pd-collect --scenarios)

    @property
    def checksum(self) -> str:
        """Everything that changes a route: its specs and the scenario events it plays, by their rates (the word
        "default" names rates that code can change) and the plan's salt."""
        from promptdrive.collector.scenarios import SCENARIO_SALT, scenario_rates

        return json_digest({"name": self.name, "version": self.version, "routes": [asdict(r) for r in self.routes],
                            "scenarios": self.scenarios, "scenario_rates": scenario_rates(self.scenarios),
                            "scenario_salt": SCENARIO_SALT})


def _route_seed(name: str, k: int) -> int:
    tag = int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)
    return int(np.random.SeedSequence([BENCH_SALT, tag, k]).generate_state(1)[0] & 0x7FFFFFFF)


def _routes(name: str, plan: list[tuple[str, float, str, str]]) -> tuple[RouteSpec, ...]:
    """(town, length [m], density, weather) per route -> RouteSpecs with benchmark seeds."""
    return tuple(RouteSpec(k, TOWNS[town].backend, town, _route_seed(name, k), length, density, weather)
                 for k, (town, length, density, weather) in enumerate(plan))


_WEATHERS = tuple(PRESETS)
_SUMO = towns_of("sumo")

BENCHMARKS = {
    "smoke": Benchmark("smoke", 2, "3 short SUMO routes (150-200 m): a quick check", _routes("smoke", [
        ("grid-small-v1", 150.0, "low", "clear_noon"), ("grid-v1", 200.0, "medium", "rain"),
        ("spider-small-v1", 150.0, "low", "night")])),
    "short": Benchmark("short", 2, "2 routes of 150-500 m in every SUMO town, mixed traffic and weather", _routes(
        "short", [(town, (150.0, 400.0)[j], DENSITIES[(i + j) % 3], _WEATHERS[(2 * i + j) % len(_WEATHERS)])
                  for i, town in enumerate(_SUMO) for j in range(2)])),
    "long": Benchmark("long", 2, "Longest6-like: a route of about 1.2 km in every SUMO town, dense traffic, "
                      "every weather", _routes("long", [(town, 1200.0, "high", _WEATHERS[i % len(_WEATHERS)])
                                                         for i, town in enumerate(_SUMO)])),
    "highway": Benchmark("highway", 2, "the highway-env scenarios, 300 m each", _routes("highway", [
        (town, 300.0, "medium", "clear_noon") for town in towns_of("highway")])),
}


def benchmark(text: str, flag: str = "--bench") -> Benchmark:
    """A benchmark by name, or its first K routes as `NAME:K` (a quick check; its checksum is its own)."""
    name, _, count = text.partition(":")
    if name not in BENCHMARKS:
        raise BadValue(f"{flag} {text!r}: expected one of {', '.join(BENCHMARKS)} (or NAME:K, its first K routes)")
    bench = BENCHMARKS[name]
    if not count:
        return bench
    if not count.isdigit() or not 1 <= int(count) <= len(bench.routes):
        raise BadValue(f"{flag} {text!r}: K must be 1 to {len(bench.routes)}, the routes of {name}")
    return replace(bench, name=text, routes=bench.routes[:int(count)])


def traffic_seed(route: RouteSpec, eval_seed: int) -> int:
    """The background traffic's seed for one evaluation seed (the route itself does not change)."""
    return int(np.random.SeedSequence([route.seed, eval_seed]).generate_state(1)[0] & 0x7FFFFFFF)
