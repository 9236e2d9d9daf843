"""Reads a route log back: its metadata, the route, the summary and typed frames (what the descriptor uses)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from .logformat import (
    LOG_FORMAT_VERSION, METADATA_PLAN, METADATA_ROUTE, PROFILE, TOPIC_AFFORDANCES, TOPIC_EGO, TOPIC_EXPERT,
    TOPIC_INFRACTION, TOPIC_OBJECTS, TOPIC_ROUTE, TOPIC_SUMMARY, TOPIC_WAYPOINTS, Affordances, EgoFrame, Frame,
    ObjectFrame, RouteFrame,
)
from .routes import Route

FRAME_TOPICS = (TOPIC_EGO, TOPIC_ROUTE, TOPIC_OBJECTS, TOPIC_AFFORDANCES, TOPIC_EXPERT, TOPIC_WAYPOINTS)


class LogError(Exception):
    """A log that cannot be read: truncated, corrupt, or not a PromptDrive route log."""

    def __init__(self, path: Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path, self.problem = path, problem


class RouteLog:
    """A finished route log. `frames()` streams; metadata and summary are read once on open."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                header = reader.get_header()
                if header.profile != PROFILE:
                    raise LogError(self.path, f"profile {header.profile!r}, expected {PROFILE!r}")
                self.library = header.library
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                self.summary = None
                self.infractions: list[dict] = []
                for _, channel, message in reader.iter_messages(topics=[TOPIC_SUMMARY, TOPIC_INFRACTION]):
                    record = json.loads(message.data)
                    if channel.topic == TOPIC_SUMMARY:
                        self.summary = record
                    else:
                        self.infractions.append(record)
        except (McapError, OSError, ValueError, EOFError) as e:  # mcap raises several kinds on a cut file
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if METADATA_ROUTE not in meta or METADATA_PLAN not in meta:
            raise LogError(self.path, f"missing metadata records {METADATA_ROUTE!r} / {METADATA_PLAN!r}")
        self.metadata = meta[METADATA_ROUTE]
        version = int(self.metadata.get("log_format_version", -1))
        if version != LOG_FORMAT_VERSION:
            raise LogError(self.path, f"log format version {version}, this reader reads {LOG_FORMAT_VERSION}")
        self.config = json.loads(self.metadata["config"])
        self.route = Route.from_dict(json.loads(meta[METADATA_PLAN]["route"]))

    def frames(self) -> Iterator[Frame]:
        m = self.metadata
        ids = dict(run=m["run"], route=int(m["route"]), town=m["town"], simulator=m["simulator"],
                   seed=int(m["seed"]), weather=m["weather"])
        parts: dict[str, dict] = {}
        current = None
        pending_infractions: list[dict] = []
        try:
            with open(self.path, "rb") as f:
                for _, channel, message in make_reader(f).iter_messages(topics=[*FRAME_TOPICS, TOPIC_INFRACTION]):
                    record = json.loads(message.data)
                    if channel.topic == TOPIC_INFRACTION:
                        pending_infractions.append(record)
                        continue
                    index = record.pop("frame")
                    if current is not None and index != current:
                        yield _frame(ids, current, parts, pending_infractions)
                        parts, pending_infractions = {}, []
                    current = index
                    parts[channel.topic] = record
        except (McapError, OSError, ValueError, EOFError) as e:
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if current is not None:
            yield _frame(ids, current, parts, pending_infractions)


def _frame(ids: dict, index: int, parts: dict[str, dict], infractions: list[dict]) -> Frame:
    ego = parts[TOPIC_EGO]
    time = ego.pop("time")
    expert = parts[TOPIC_EXPERT]
    labels = parts[TOPIC_WAYPOINTS]
    return Frame(
        **ids, index=index, time=time, ego=EgoFrame(**ego), plan=RouteFrame(**parts[TOPIC_ROUTE]),
        objects=[ObjectFrame(**o) for o in parts[TOPIC_OBJECTS]["objects"]],
        affordances=Affordances(**parts[TOPIC_AFFORDANCES]), reason=expert["reason"],
        waypoints=labels["points"], waypoints_valid=labels["valid"], infractions=infractions,
    )
