"""Reads a route log back: its metadata, the route, the summary and typed frames (what the descriptor uses)."""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import make_reader

from promptdrive.common.definitions import TICK_HZ
from promptdrive.common.errors import PromptDriveError
from .logformat import (
    LOG_FORMAT_VERSION, METADATA_PLAN, METADATA_ROUTE, METADATA_SENSORS, PROFILE, TOPIC_AFFORDANCES, TOPIC_CAMERA,
    TOPIC_AGENT, TOPIC_EGO, TOPIC_EXPERT, TOPIC_INFRACTION, TOPIC_LIDAR, TOPIC_OBJECTS, TOPIC_ROUTE, TOPIC_SUMMARY,
    TOPIC_WAYPOINTS, Frame, from_message, to_message,
)
from .routes import Route

_OP_CHUNK, _OP_MESSAGE = 0x06, 0x05  # MCAP record opcodes
_RECORD = struct.Struct("<BQ")  # opcode, length
_CHUNK = struct.Struct("<QQQII")  # start time, end time, uncompressed size, crc, length of the compression name
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time; the data follows
_CUT = (McapError, OSError, ValueError, EOFError, DecodeError, struct.error, zstandard.ZstdError, RuntimeError)

FRAME_TOPICS = (TOPIC_EGO, TOPIC_ROUTE, TOPIC_OBJECTS, TOPIC_AFFORDANCES, TOPIC_EXPERT, TOPIC_WAYPOINTS)
SENSOR_TOPICS = {TOPIC_CAMERA: CompressedImage, TOPIC_LIDAR: RawImage}  # protobuf, decoded with these classes


class LogError(PromptDriveError):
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
                reader = make_reader(f, validate_crcs=True)
                header = reader.get_header()
                if header.profile != PROFILE:
                    raise LogError(self.path, f"profile {header.profile!r}, expected {PROFILE!r}")
                self.library = header.library
                meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                self._index = reader.get_summary()  # mcap's summary section: chunk indexes, channels
                self.summary = None
                self.infractions: list[dict] = []
                for _, topic, data in _messages(f, (TOPIC_SUMMARY, TOPIC_INFRACTION), self._index):
                    record = _as_written(topic, json.loads(data))
                    if topic == TOPIC_SUMMARY:
                        self.summary = record
                    else:
                        self.infractions.append(record)
        except _CUT as e:  # mcap raises several kinds on a cut file
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if METADATA_ROUTE not in meta or METADATA_PLAN not in meta:
            raise LogError(self.path, f"missing metadata records {METADATA_ROUTE!r} / {METADATA_PLAN!r}")
        self.metadata = meta[METADATA_ROUTE]
        version = int(self.metadata.get("log_format_version", -1))
        if version != LOG_FORMAT_VERSION:
            raise LogError(self.path, f"log format version {version}, this reader reads {LOG_FORMAT_VERSION}")
        self.config = json.loads(self.metadata["config"])
        # Whether every frame has a camera image or a range image (the rig records one per frame when enabled).
        self.has_sensors = self.config.get("sensors", "none") != "none"
        # Calibration of the sensors the route was recorded with ({} without sensors).
        self.sensors = json.loads(meta.get(METADATA_SENSORS, {}).get("calibration", "{}"))
        # Whose labels the frames hold: {} the driven car's (the expert drove), {"kind": DAGGER_LABELS, ...} the
        # expert's where an agent drove (logformat.DAGGER_LABELS).
        self.labels = json.loads(self.metadata.get("labels", "{}"))
        # The simulation's tick rate the log was recorded at (every log holds it; the clock of common/definitions).
        self.tick_hz = int(self.metadata.get("tick_hz", TICK_HZ))
        if self.tick_hz != TICK_HZ:
            raise LogError(self.path, f"recorded at {self.tick_hz} Hz; this reader's stages tick at {TICK_HZ} Hz")
        self.route = Route.from_dict(json.loads(meta[METADATA_PLAN]["route"]))
        # Recovery data (pd-collect --perturb): the episodes planned ([start, end, steer, pedal]) and the frames whose
        # applied control was a perturbed one, with that control; {} without.
        self.perturbation = json.loads(self.metadata.get("perturbation", "{}"))
        self.episodes = [tuple(e) for e in self.perturbation.get("episodes", [])]
        self.perturbed_frames = {int(k): v for k, v in self.perturbation.get("frames", {}).items()}

    def frames(self, sensors: bool = True) -> Iterator[Frame]:
        """Every recorded frame in order; all messages of a frame share its timestamp. With `sensors=False` the
        camera and range image are not read (`camera_jpeg` and `range_cm` stay None)."""
        m = self.metadata
        ids = dict(run=m["run"], route=int(m["route"]), town=m["town"], simulator=m["simulator"],
                   seed=int(m["seed"]), weather=m["weather"])
        parts: dict[str, object] = {}
        current = None
        pending_infractions: list[dict] = []
        try:
            with open(self.path, "rb") as f:
                topics = (*FRAME_TOPICS, *(SENSOR_TOPICS if sensors else ()), TOPIC_INFRACTION)
                for log_time, topic, data in _messages(f, topics, self._index):
                    if topic == TOPIC_INFRACTION:
                        pending_infractions.append(_as_written(TOPIC_INFRACTION, json.loads(data)))
                        continue
                    if current is not None and log_time != current:
                        yield self._marked(_frame(ids, parts, pending_infractions, current))
                        parts, pending_infractions = {}, []
                    current = log_time
                    if topic in SENSOR_TOPICS:
                        parts[topic] = SENSOR_TOPICS[topic].FromString(data)
                    else:
                        parts[topic] = json.loads(data)
        except _CUT as e:
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if current is not None:
            yield self._marked(_frame(ids, parts, pending_infractions, current))

    def agent_answers(self) -> dict[int, dict]:
        """An evaluation log's /agent/output by frame log time [ns]: what the agent that drove answered (the control
        it held, its waypoints, an LM's text, re-queries, latency); {} for a log no agent drove."""
        return self.messages_by_time(TOPIC_AGENT)

    def expert_decisions(self) -> dict[int, dict]:
        """/expert/decision by frame log time [ns]: what the expert would have done at each frame (its control,
        reason and cause), also where another agent drove."""
        return self.messages_by_time(TOPIC_EXPERT)

    def messages_by_time(self, topic: str) -> dict[int, dict]:
        """One JSON topic's messages by log time [ns]."""
        try:
            with open(self.path, "rb") as f:
                return {t: json.loads(data) for t, _, data in _messages(f, (topic,), self._index)}
        except _CUT as e:
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e

    def _marked(self, frame: Frame) -> Frame:
        """The frame, marked perturbed where the control applied at its tick was a perturbed one."""
        frame.perturbed = frame.index in self.perturbed_frames
        return frame

    def sensor_frames(self) -> Iterator[tuple[int, bytes | None, np.ndarray | None]]:
        """(log time [ns], camera JPEG, range image) of every frame that has either, in frame order: what `frames()`
        gives as `log_time_ns`, `camera_jpeg` and `range_cm` for those frames, reading nothing else (for copying
        the sensor columns)."""
        parts: dict[str, object] = {}
        current = None
        try:
            with open(self.path, "rb") as f:
                for log_time, topic, data in _messages(f, tuple(SENSOR_TOPICS), self._index):
                    if current is not None and log_time != current:
                        yield (current, *_sensors(parts))
                        parts = {}
                    current = log_time
                    parts[topic] = SENSOR_TOPICS[topic].FromString(data)
        except _CUT as e:
            raise LogError(self.path, f"unreadable MCAP ({type(e).__name__}: {e})") from e
        if current is not None:
            yield (current, *_sensors(parts))


def _messages(f: BinaryIO, topics: tuple[str, ...], summary) -> Iterator[tuple[int, str, bytes]]:
    """(log time, topic, data) of the messages on `topics`, in the order of mcap's `iter_messages` (by log time,
    ties in file order). `summary`: the file's mcap summary (None if it has none).

    The logs PromptDrive writes have their chunks in time order, so the chunks are read one after the other and
    their records cut with `struct` (a few times faster than mcap's reader); any other file goes through mcap."""
    chunks = summary.chunk_indexes if summary is not None else []
    in_order = all(a.message_end_time <= b.message_start_time and a.chunk_start_offset < b.chunk_start_offset
                   for a, b in pairwise(chunks))
    if not chunks or not in_order or any(not c.message_index_offsets for c in chunks):
        f.seek(0)
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages(topics=list(topics)):
            yield message.log_time, channel.topic, message.data
        return
    wanted = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in topics}
    for chunk in chunks:
        if wanted.keys().isdisjoint(chunk.message_index_offsets):
            continue
        messages = _chunk_messages(f, chunk, wanted)
        if any(a[0] > b[0] for a, b in pairwise(messages)):
            messages.sort(key=lambda m: m[0])  # stable: ties stay in file order, as mcap orders them
        yield from messages


def _chunk_messages(f: BinaryIO, chunk, wanted: dict[int, str]) -> list[tuple[int, str, bytes]]:
    """The (log time, topic, data) of one chunk's messages on the `wanted` channels, in file order."""
    f.seek(chunk.chunk_start_offset)
    raw = f.read(chunk.chunk_length)
    if len(raw) != chunk.chunk_length or raw[0] != _OP_CHUNK:
        raise McapError(f"chunk at {chunk.chunk_start_offset}: cut or not a chunk record")
    pos = _RECORD.size
    _, _, size, crc, name_len = _CHUNK.unpack_from(raw, pos)
    pos += _CHUNK.size
    compression = raw[pos:pos + name_len].decode()
    pos += name_len
    (length,) = struct.unpack_from("<Q", raw, pos)
    pos += 8
    body = raw[pos:pos + length]
    if compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
    elif compression == "lz4":
        import lz4.frame  # optional, as in mcap; PromptDrive writes zstd

        data = lz4.frame.decompress(body)
    elif compression == "":
        data = body
    else:
        raise McapError(f"chunk at {chunk.chunk_start_offset}: unknown compression {compression!r}")
    if len(data) != size:
        raise McapError(f"chunk at {chunk.chunk_start_offset}: {len(data)} bytes, its header says {size}")
    if crc and zlib.crc32(data) != crc:  # 0: the writer computed none
        raise McapError(f"chunk at {chunk.chunk_start_offset}: CRC mismatch (damaged bytes)")
    out = []
    pos, end = 0, len(data)
    record, message, head = _RECORD.unpack_from, _MESSAGE.unpack_from, _RECORD.size + _MESSAGE.size
    while pos < end:
        op, length = record(data, pos)
        if pos + _RECORD.size + length > end:
            raise McapError(f"chunk at {chunk.chunk_start_offset}: a record runs past its end")
        if op == _OP_MESSAGE:
            cid, _, log_time, _ = message(data, pos + _RECORD.size)
            topic = wanted.get(cid)
            if topic is not None:
                out.append((log_time, topic, data[pos + head:pos + _RECORD.size + length]))
        pos += _RECORD.size + length
    return out


def _frame(ids: dict, parts: dict, infractions: list[dict], log_time_ns: int) -> Frame:
    ego = parts[TOPIC_EGO]
    expert = from_message(TOPIC_EXPERT, parts[TOPIC_EXPERT])
    labels = from_message(TOPIC_WAYPOINTS, parts[TOPIC_WAYPOINTS])
    camera_jpeg, range_cm = _sensors(parts)
    return Frame(
        **ids, index=ego["frame"], time=ego["time"], log_time_ns=log_time_ns, ego=from_message(TOPIC_EGO, ego),
        plan=from_message(TOPIC_ROUTE, parts[TOPIC_ROUTE]),
        objects=from_message(TOPIC_OBJECTS, parts[TOPIC_OBJECTS]).objects,
        affordances=from_message(TOPIC_AFFORDANCES, parts[TOPIC_AFFORDANCES]), reason=expert.reason,
        cause=expert.cause, cause_distance=expert.cause_distance, blocker_id=expert.blocker_id,
        waypoints=labels.points, waypoints_valid=labels.valid, infractions=infractions,
        camera_jpeg=camera_jpeg, range_cm=range_cm,
    )


def _as_written(topic: str, record: dict) -> dict:
    """A record the reader hands on as a dict (infractions, the summary) with this version's fields only."""
    return to_message(topic, from_message(topic, record))


def _sensors(parts: dict) -> tuple[bytes | None, np.ndarray | None]:
    camera = parts.get(TOPIC_CAMERA)
    lidar = parts.get(TOPIC_LIDAR)
    return (camera.data if camera is not None else None,
            np.frombuffer(lidar.data, dtype="<u2").reshape(lidar.height, lidar.width) if lidar is not None else None)
