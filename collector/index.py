"""The run's index: one row per route, in `routes.parquet` and beside its log as `routes/<name>.json`.

A row is a RouteRow. Its columns are its fields, with the infraction counts as `n_<kind>` and, in evaluations,
the agent's statistics; the row reads like the index's record by column name (`row["n_blocked"]`), so a row
from the runner, one of a crash and one read back from a file are the same thing.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields

from .config import RouteSpec
from .infractions import INFRACTION_KINDS, RouteScore
from .logformat import LOG_FORMAT_VERSION

COUNT_PREFIX = "n_"  # the column of an infraction kind's count


@dataclass
class AgentStats:
    """How an evaluated agent answered over the route (the evaluator's records carry them)."""

    agent_calls: int
    agent_latency_p50_ms: float
    agent_latency_p95_ms: float
    requeries: int
    parse_failures: int
    uncertainty_triggers: int = 0  # driver+lm: answers where the LM corrected the driver


_AGENT_COLUMNS = tuple(f.name for f in fields(AgentStats))


@dataclass
class RouteRow(Mapping):
    route: int  # the route's index in the run's plan
    name: str  # route-NNNNN: its log's and row file's name
    log: str  # the log's path in the run folder; "" when the route crashed
    status: str  # ok | failed
    failure: str  # "" | the monitor's reason (route_deviation, blocked, timeout) | agent_error: … | agent_timeout: …
    # | error: <the exception> (the simulation crashed)
    simulator: str
    town: str
    seed: int
    density: str
    weather: str
    length_m: float  # [m] of the route
    frames: int  # recorded
    ticks: int  # simulated (20 Hz)
    sim_time_s: float  # [s]
    wall_time_s: float  # [s] what the route took (not reproducible, unlike the rest)
    route_completion: float  # RC [%]
    infraction_penalty: float  # IP in [0, 1]
    driving_score: float  # DS [%]
    driven_m: float  # [m]
    outside_lanes_m: float  # [m]
    infractions: dict[str, int]  # count per kind, every one of INFRACTION_KINDS (columns n_<kind>)
    agent: AgentStats | None = None  # evaluations only
    # The log's size, hash and format, which collect records once the log is written and checks on resume.
    log_bytes: int | None = None
    log_sha256: str | None = None
    log_format_version: int | None = None
    # Recovery data (pd-collect --perturb): the infractions that fell inside a perturbation episode; None without.
    perturbed_infractions: int | None = None

    @classmethod
    def driven(cls, spec: RouteSpec, log: str, failure: str, length_m: float, frames: int, ticks: int,
               sim_time_s: float, wall_time_s: float, score: RouteScore, agent: AgentStats | None = None,
               perturbed_infractions: int | None = None) -> RouteRow:
        """The row of a route that ran to its end (completed or failed) and wrote its log."""
        return cls(route=spec.index, name=spec.name, log=log, status="ok" if not failure else "failed",
                   failure=failure, simulator=spec.simulator, town=spec.town, seed=spec.seed, density=spec.density,
                   weather=spec.weather, length_m=length_m, frames=frames, ticks=ticks, sim_time_s=sim_time_s,
                   wall_time_s=wall_time_s, route_completion=score.route_completion,
                   infraction_penalty=score.infraction_penalty, driving_score=score.driving_score,
                   driven_m=score.driven_m, outside_lanes_m=score.outside_lanes_m,
                   infractions={k: score.counts[k] for k in INFRACTION_KINDS}, agent=agent,
                   perturbed_infractions=perturbed_infractions)

    @classmethod
    def crashed(cls, spec: RouteSpec, error: str, wall_time_s: float) -> RouteRow:
        """The row of a route that crashed: no log, the error kept, nothing scored (IP 1, as no infraction)."""
        return cls(route=spec.index, name=spec.name, log="", status="failed", failure=f"error: {error}",
                   simulator=spec.simulator, town=spec.town, seed=spec.seed, density=spec.density,
                   weather=spec.weather, length_m=0.0, frames=0, ticks=0, sim_time_s=0.0,
                   wall_time_s=round(wall_time_s, 3), route_completion=0.0, infraction_penalty=1.0,
                   driving_score=0.0, driven_m=0.0, outside_lanes_m=0.0,
                   infractions=dict.fromkeys(INFRACTION_KINDS, 0), log_bytes=0, log_sha256="",
                   log_format_version=LOG_FORMAT_VERSION)

    @property
    def simulation_crashed(self) -> bool:
        """The simulation crashed: the route was not driven to an end (it is run again on resume)."""
        return self.failure.startswith("error")

    def columns(self) -> dict:
        """The row as the index stores it, in column order; what a row does not have (the agent's statistics
        outside evaluations, the log's size before it is written) has no column."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "infractions":
                out.update({f"{COUNT_PREFIX}{k}": value[k] for k in INFRACTION_KINDS})
            elif f.name == "agent":
                if value is not None:
                    out.update(asdict(value))
            elif value is not None or f.name not in _OPTIONAL:
                out[f.name] = value
        return out

    @classmethod
    def from_columns(cls, columns: Mapping) -> RouteRow:
        """A collection's row read back (a row file's JSON: it has every column but the agent's); KeyError when a
        column is missing."""
        plain = {f.name: columns[f.name] if f.name not in _LATER else columns.get(f.name)
                 for f in fields(cls) if f.name not in ("infractions", "agent")}
        agent = AgentStats(**{k: columns[k] for k in _AGENT_COLUMNS}) if _AGENT_COLUMNS[0] in columns else None
        return cls(**plain, infractions={k: columns[f"{COUNT_PREFIX}{k}"] for k in INFRACTION_KINDS}, agent=agent)

    # The index's record by column name (what the evaluator's records and the benchmarks read).
    def __getitem__(self, column: str):
        return self.columns()[column]

    def __iter__(self) -> Iterator[str]:
        return iter(self.columns())

    def __len__(self) -> int:
        return len(self.columns())


_OPTIONAL = frozenset({"log_bytes", "log_sha256", "log_format_version", "perturbed_infractions"})
_LATER = frozenset({"perturbed_infractions"})  # columns a row written before they existed lacks
