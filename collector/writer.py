"""A thin writer over `mcap.writer.Writer`: a schema registered on a topic's first message, JSON or protobuf
messages by topic, the library stamped in the header, and the file under its final name only once it is complete."""

from __future__ import annotations

import json
import os
from pathlib import Path

from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

from promptdrive.common.outputs import temporary_name

from . import __version__
from .logformat import PROFILE, PROTOBUF_TOPICS, SCHEMA_OF_TOPIC, schema_bytes


class RouteLogWriter:
    """Use as a context manager; on an exception the temporary file is removed and nothing appears."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.tmp = temporary_name(self.path)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence = 0

    def __enter__(self) -> "RouteLogWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.tmp, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=1024 * 1024)
        self._writer.start(profile=PROFILE, library=f"promptdrive {__version__}")
        return self

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.add_metadata(name, values)

    def write(self, topic: str, time_s: float, payload) -> None:
        """`payload`: a dict on JSON topics, a protobuf message on the topics of PROTOBUF_TOPICS."""
        proto = topic in PROTOBUF_TOPICS
        channel = self._channels.get(topic)
        if channel is None:
            schema_name = SCHEMA_OF_TOPIC[topic]
            schema = self._schemas.get(schema_name)
            if schema is None:
                if proto:
                    data = build_file_descriptor_set(type(payload)).SerializeToString()
                    schema = self._writer.register_schema(schema_name, "protobuf", data)
                else:
                    schema = self._writer.register_schema(schema_name, "jsonschema", schema_bytes(schema_name))
                self._schemas[schema_name] = schema
            channel = self._writer.register_channel(topic, "protobuf" if proto else "json", schema)
            self._channels[topic] = channel
        t = int(round(time_s * 1e9))
        data = payload.SerializeToString() if proto else json.dumps(payload, separators=(",", ":")).encode()
        self._writer.add_message(channel, log_time=t, data=data, publish_time=t, sequence=self._sequence)
        self._sequence += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            try:
                if exc_type is None:
                    self._writer.finish()
                    self._file.flush()
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
        except BaseException:
            self.tmp.unlink(missing_ok=True)  # a log that could not be finished (a full disk) leaves nothing
            raise
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
