"""Where a corpus lives: a local folder, or a prefix of an object store (`s3://bucket/prefix`) through pyarrow's S3
file system (docs/scaling.md, "Object stores"). The readers of a corpus (its info.json, the shards' sizes and
hashes, their row groups) go through these functions, so a corpus on S3 is read, verified and streamed as a local
one is. The endpoint, region and credentials are the AWS SDK's own settings (AWS_ENDPOINT_URL, AWS_REGION,
AWS_ACCESS_KEY_ID, ... or ~/.aws): nothing of them is a flag.

An object store has no rename: a corpus there is complete once its info.json exists (written last, in one PUT, as
every object is), which is what every reader opens first (describe.publish_corpus)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from .errors import PromptDriveError
from .hashing import sha256_of

SCHEMES = ("s3://",)
CHUNK = 8 << 20  # [bytes] read at a time (hashing an object, uploading a file)

_filesystems: dict[str, object] = {}  # per process and bucket: pyarrow's S3 file system (a client each)


class StorageProblem(PromptDriveError):
    """An object store that cannot be reached or read: names the URL and what the store answered."""


def is_remote(location: str | Path) -> bool:
    return str(location).startswith(SCHEMES)


def location(text: str) -> str | Path:
    """An argparse type: a URL stays a string (a Path would fold its `//`), anything else is a Path."""
    return text if is_remote(text) else Path(text)


def join(root: str | Path, *names: str) -> str | Path:
    if is_remote(root):
        return "/".join([str(root).rstrip("/"), *names])
    return Path(root, *names)


def _split(url: str) -> tuple[object, str]:
    """(pyarrow file system, path in it) of an s3:// URL."""
    from pyarrow import fs

    path = str(url)[len("s3://"):].strip("/")
    bucket = path.split("/", 1)[0]
    if not bucket:
        raise StorageProblem(f"{url}: no bucket (expected s3://bucket/prefix)")
    if bucket not in _filesystems:
        try:
            _filesystems[bucket] = fs.FileSystem.from_uri(f"s3://{bucket}")[0]
        except (OSError, ValueError) as e:
            raise StorageProblem(f"{url}: {e}") from None
    return _filesystems[bucket], path


def _store_error(url, e: Exception) -> StorageProblem:
    return StorageProblem(f"{url}: the object store answered: {str(e).splitlines()[0]}")


def file_size(path: str | Path) -> int | None:
    """The size of a file or object, None when there is none."""
    if not is_remote(path):
        p = Path(path)
        return p.stat().st_size if p.is_file() else None
    from pyarrow import fs

    filesystem, key = _split(path)
    try:
        info = filesystem.get_file_info(key)
    except OSError as e:
        raise _store_error(path, e) from None
    return info.size if info.type == fs.FileType.File else None


def open_input(path: str | Path):
    """A random-access file to read (what pq.ParquetFile takes)."""
    if not is_remote(path):
        return str(path)
    filesystem, key = _split(path)
    try:
        return filesystem.open_input_file(key)
    except OSError as e:
        raise _store_error(path, e) from None


def read_bytes(path: str | Path) -> bytes:
    if not is_remote(path):
        return Path(path).read_bytes()
    source = open_input(path)
    try:
        return source.read()
    except OSError as e:
        raise _store_error(path, e) from None
    finally:
        source.close()


def sha256(path: str | Path) -> str:
    """The sha256 of a file or object, streamed."""
    if not is_remote(path):
        return sha256_of(Path(path))
    digest = hashlib.sha256()
    filesystem, key = _split(path)
    try:
        with filesystem.open_input_stream(key) as source:
            while block := source.read(CHUNK):
                digest.update(block)
    except OSError as e:
        raise _store_error(path, e) from None
    return digest.hexdigest()


def list_files(root: str) -> dict[str, int]:
    """Every object under an s3:// prefix: its path relative to the prefix -> its size (none: {})."""
    from pyarrow import fs

    filesystem, key = _split(root)
    try:
        found = filesystem.get_file_info(fs.FileSelector(key, recursive=True, allow_not_found=True))
    except OSError as e:
        raise _store_error(root, e) from None
    return {f.path[len(key) + 1:]: f.size for f in found if f.type == fs.FileType.File}


def put_file(local: Path, url: str) -> None:
    """Upload a local file to `url` (one object: it exists only once whole)."""
    filesystem, key = _split(url)
    try:
        with open(local, "rb") as f, filesystem.open_output_stream(key) as sink:
            while block := f.read(CHUNK):
                sink.write(block)
    except OSError as e:
        raise _store_error(url, e) from None


def put_bytes(url: str, data: bytes) -> None:
    filesystem, key = _split(url)
    try:
        with filesystem.open_output_stream(key) as sink:
            sink.write(data)
    except OSError as e:
        raise _store_error(url, e) from None


def delete(url: str) -> None:
    filesystem, key = _split(url)
    try:
        filesystem.delete_file(key)
    except FileNotFoundError:
        pass
    except OSError as e:
        raise _store_error(url, e) from None
