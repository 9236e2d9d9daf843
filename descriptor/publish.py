"""`pd-describe RUN --out s3://bucket/prefix`: the corpus is built in a local staging folder (so that a killed build
resumes from its described logs, as a local one does), then published to the prefix in an order that no reader
can mistake for a whole corpus before it is one (common/storage.py):

1. the prefix is claimed: empty, a corpus (its info.json) or a publish of ours under way (PUBLISHING, naming the
   info.json it publishes); anything else is the user's and refused;
2. PUBLISHING is written, and the old info.json deleted: from here no reader opens the prefix as a corpus;
3. every file of the new corpus but info.json is uploaded (on a resumed publish of the same build, one already
   there at its size is skipped: an object exists only once whole), then the old build's files that the new one
   does not have are deleted (only those named as a corpus's own: corpus_owns; the user's objects stay);
4. info.json is written: the corpus is complete; PUBLISHING is deleted, and so is the staging folder.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

from promptdrive.collector.towns import cache_root
from promptdrive.common import storage
from promptdrive.common.outputs import OutputRefused, files_under
from promptdrive.datasets.card import corpus_owns
from promptdrive.datasets.format import INFO_FILE

PUBLISHING = ".promptdrive-publishing"  # under the prefix while a publish runs: the sha256 of its info.json


def staging_folder(url: str) -> Path:
    """Where the corpus for `url` is built before it is published: under the cache, one folder per URL (a rerun
    resumes there), named as the prefix's last part (the card names the corpus by its folder)."""
    name = url.rstrip("/").rsplit("/", 1)[-1]
    key = hashlib.sha256(url.rstrip("/").encode()).hexdigest()[:16]
    return cache_root() / "staging" / key / name


def claim_prefix(url: str) -> dict[str, int]:
    """The objects under `url` once it may be published to (refuses, naming them, a prefix of the user's)."""
    bucket_and_prefix = url[len("s3://"):].strip("/")
    if "/" not in bucket_and_prefix:
        raise OutputRefused(f"--out {url}: a bucket's root; give a prefix of its own (s3://bucket/corpora/NAME)")
    found = storage.list_files(url)
    if found and INFO_FILE not in found and PUBLISHING not in found:
        shown = ", ".join(sorted(found)[:5])
        raise OutputRefused(f"--out {url}: holds objects that are not a PromptDrive corpus ({shown}); it is left "
                            "as it is: choose a new or empty prefix")
    return found


def publish_corpus(staged: Path, url: str, quiet: bool = False) -> list[str]:
    """Upload the complete corpus in `staged` to `url` (the module's steps); returns what was uploaded."""
    url = url.rstrip("/")
    found = claim_prefix(url)
    info_sha = storage.sha256(staged / INFO_FILE)
    resumed = found.get(PUBLISHING) is not None and storage.read_bytes(
        storage.join(url, PUBLISHING)).decode().strip() == info_sha
    storage.put_bytes(storage.join(url, PUBLISHING), f"{info_sha}\n".encode())
    storage.delete(storage.join(url, INFO_FILE))
    names = [n for n in files_under(staged) if n != INFO_FILE]
    uploaded = []
    for name in names:
        if resumed and found.get(name) == (staged / name).stat().st_size:
            continue  # uploaded whole by the publish that was interrupted
        storage.put_file(staged / name, storage.join(url, name))
        uploaded.append(name)
    for name in sorted(set(found) - set(names) - {INFO_FILE, PUBLISHING}):
        if corpus_owns(name):  # a shard or plot of the old build that this one does not have
            storage.delete(storage.join(url, name))
    storage.put_file(staged / INFO_FILE, storage.join(url, INFO_FILE))
    uploaded.append(INFO_FILE)
    storage.delete(storage.join(url, PUBLISHING))
    if not quiet:
        print(f"pd-describe: published {len(names) + 1} files to {url} ({len(uploaded)} uploaded)", file=sys.stderr)
    shutil.rmtree(staged.parent, ignore_errors=True)
    return uploaded
