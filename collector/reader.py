"""Reads a route log back: its metadata, the route, the summary and typed frames (what the descriptor uses)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader

from .logformat import (
    LOG_FORMAT_VERSION, METADATA_PLAN, METADATA_ROUTE, METADATA_SENSORS, PROFILE, TOPIC_AFFORDANCES, TOPIC_CAMERA,
    TOPIC_EGO, TOPIC_EXPERT, TOPIC_INFRACTION, TOPIC_LIDAR, TOPIC_OBJECTS, TOPIC_ROUTE, TOPIC_SUMMARY,
    TOPIC_WAYPOINTS, Affordances, EgoFrame, Frame, ObjectFrame, RouteFrame,
)
from .routes import Route

FRAME_TOPICS = (TOPIC_EGO, TOPIC_ROUTE, TOPIC_OBJECTS, TOPIC_AFFORDANCES, TOPIC_EXPERT, TOPIC_WAYPOINTS)
SENSOR_TOPICS = {TOPIC_CAMERA: CompressedImage, TOPIC_LIDAR: RawImage}  # protobuf, decoded with these classes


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
        # Calibration of the sensors the route was recorded with ({} without sensors).
        self.sensors = json.loads(meta.get(METADATA_SENSORS, {}).get("calibration", "{}"))
        self.route = Route.from_dict(json.loads(meta[METADATA_PLAN]["route"]))

    def frames(self) -> Iterator[Frame]:
        """Every recorded frame in order; all messages of a frame share its timestamp."""
        m = self.metadata
        ids = dict(run=m["run"], route=int(m["route"]), town=m["town"], simulator=m["simulator"],
                   seed=int(m["seed"]), weather=m["weather"])
        parts: dict[str, object] = {}
        current = None
        pending_infractions: list[dict] = []
        try:
            with open(self.path, "rb") as f:
                topics = [*FRAME_TOPICS, *SENSOR_TOPICS, TOPIC_INFRACTION]
                for _, channel, message in make_reader(f).iter_messages(topics=topics):
                    if channel.topic == TOPIC_INFRACTION:
                        pending_infractions.append(json.loads(message.data))
                        continue
                    if current is not None and message.log_time != current:
                        yield _frame(ids, parts, pending_infractions)
                        parts, pending_infractions = {}, []
                    current = message.log_time
                    if channel.topic in SENSOR_TOPICS:
                        parts[channel.topic] = SENSOR_TOPICS[channel.topic].FromString(message.data)
                    else:
                        parts[channel.topic] = json.loads(message.data)
        except (McapError, OSError, ValueError, EOFError, DecodeError) as e:
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if current is not None:
            yield _frame(ids, parts, pending_infractions)


def _frame(ids: dict, parts: dict, infractions: list[dict]) -> Frame:
    ego = dict(parts[TOPIC_EGO])
    index = ego.pop("frame")
    time = ego.pop("time")
    strip = lambda d: {k: v for k, v in d.items() if k != "frame"}  # noqa: E731
    expert = parts[TOPIC_EXPERT]
    labels = parts[TOPIC_WAYPOINTS]
    camera = parts.get(TOPIC_CAMERA)
    lidar = parts.get(TOPIC_LIDAR)
    return Frame(
        **ids, index=index, time=time, ego=EgoFrame(**ego), plan=RouteFrame(**strip(parts[TOPIC_ROUTE])),
        objects=[ObjectFrame(**o) for o in parts[TOPIC_OBJECTS]["objects"]],
        affordances=Affordances(**strip(parts[TOPIC_AFFORDANCES])), reason=expert["reason"],
        waypoints=labels["points"], waypoints_valid=labels["valid"], infractions=infractions,
        camera_jpeg=camera.data if camera is not None else None,
        range_cm=np.frombuffer(lidar.data, dtype="<u2").reshape(lidar.height, lidar.width) if lidar is not None
        else None,
    )
