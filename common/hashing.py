"""Hashes the stages agree on: a file's sha256, a JSON value's digest, and the hashed draw."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path


def sha256_of(path: Path) -> str:
    """The sha256 of a file's bytes, read in 1 MiB blocks (shards and checkpoints can be large)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def json_digest(value, length: int = 16) -> str:
    """The first `length` hex digits of the sha256 of `value` as sorted-key JSON: a config's or a benchmark's
    identity."""
    return hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:length]


def uniform_of(*parts) -> float:
    """A uniform number in [0, 1) drawn from `parts` (a kind, a seed, ids): the same in every process, run and
    build, whatever the order things are done in (DAgger's mixing, the corpus's task and cruise draws)."""
    digest = hashlib.sha256(":".join(map(str, parts)).encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64
