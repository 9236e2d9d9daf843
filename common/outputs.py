"""Output folders: a command writes only into a folder that is new, empty or already an output of its own kind,
and never into, onto or above one of its inputs. Every command that writes a folder (collect, describe, train)
claims it here first, so that no command deletes or replaces what the user owns."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import PromptDriveError
from .storage import is_remote


NAME_SLACK = 24  # bytes a temporary name may add to an output's name (".partial", ".tmp-<pid>")


class OutputRefused(PromptDriveError, ValueError):
    """An output folder that the command may not write: names the flag, the folder and why."""


@dataclass(frozen=True)
class OutputKind:
    name: str  # what the command writes: "run", "corpus", ...
    what_marks_it: str  # how one is recognised, for the message
    owns: Callable[[Path], bool]  # whether an existing, non-empty folder is one


def claim_output(out: str | Path, kind: OutputKind, inputs: dict[str, str | Path] | None = None,
                 flag: str = "--out") -> Path:
    """The absolute path of `out` once it is safe to write: refuses (OutputRefused) a folder that is a file, that
    is or holds or lies inside one of `inputs` ({what: path}), or that exists, is not empty and is not a `kind`."""
    if str(out) == "":
        raise OutputRefused(f"{flag}: empty path; expected a folder")
    if str(out).startswith("s3:/"):  # a Path folds s3:// into s3:/: without this, a local folder named "s3:"
        raise OutputRefused(f"{flag} {out}: an object store; only a corpus is written there (pd-describe --out "
                            "s3://bucket/prefix): give a local or mounted folder")
    absolute = Path(os.path.abspath(out))
    if absolute.parent == absolute:
        raise OutputRefused(f"{flag} {out}: the file system's root; expected a folder of its own")
    _check_name_length(out, absolute, flag)  # first: a name over the limit makes every later stat() raise
    real = absolute.resolve()
    for what, path in (inputs or {}).items():
        if path is None or is_remote(path):  # an object store's input is no folder here
            continue
        source = Path(path).resolve()
        if real == source:
            raise OutputRefused(f"{flag} {out}: is the {what} ({path}); choose another folder")
        if source in real.parents:
            raise OutputRefused(f"{flag} {out}: lies inside the {what} ({path}); choose a folder outside it")
        if real in source.parents:
            raise OutputRefused(f"{flag} {out}: holds the {what} ({path}); writing there would replace it, "
                                "choose a folder beside it")
    if absolute.exists() or absolute.is_symlink():
        if not absolute.is_dir():
            raise OutputRefused(f"{flag} {out}: is a file, expected a folder")
        if any(absolute.iterdir()) and not kind.owns(absolute):
            raise OutputRefused(f"{flag} {out}: exists and is not a PromptDrive {kind.name} ({kind.what_marks_it}); "
                                f"it is left as it is: choose a new or empty folder")
    parent = absolute.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputRefused(f"{flag} {out}: cannot create {parent} ({e.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise OutputRefused(f"{flag} {out}: {parent} is not writable")
    return absolute


def claim_output_file(out: str | Path, inputs: dict[str, str | Path], flag: str,
                      ours: Callable[[Path], bool] = lambda path: False) -> Path:
    """The absolute path of a file a command writes beside its main output (--json, --csv): refuses (OutputRefused)
    a folder, one of `inputs` ({what: path}) or a path inside one, and an existing file that `ours` does not
    recognise as one this command wrote."""
    if str(out) == "":
        raise OutputRefused(f"{flag}: empty path; expected a file")
    absolute = Path(os.path.abspath(out))
    _check_name_length(out, absolute, flag)
    real = absolute.resolve()
    for what, path in inputs.items():
        if is_remote(path):
            continue
        source = Path(path).resolve()
        if real == source or source in real.parents:
            raise OutputRefused(f"{flag} {out}: {'is' if real == source else 'lies inside'} the {what} ({path}); "
                                "writing there would change an input, choose a path outside it")
    if absolute.is_dir():
        raise OutputRefused(f"{flag} {out}: is a folder, expected a file")
    if absolute.exists() and not ours(absolute):
        raise OutputRefused(f"{flag} {out}: exists and is not one this command wrote; it is left as it is: choose "
                            "a new file")
    if not absolute.parent.is_dir():
        raise OutputRefused(f"{flag} {out}: its folder {absolute.parent} does not exist")
    return absolute


def _check_name_length(out, absolute: Path, flag: str) -> None:
    """OutputRefused where a folder on the way is named past the file system's limit, or the output's own name
    leaves no room for the temporary names it is written under (the limit of the nearest folder that exists)."""
    existing = absolute.parent
    while not os.path.isdir(existing) and existing.parent != existing:
        existing = existing.parent
    name_max = os.pathconf(existing, "PC_NAME_MAX")
    for part in absolute.parent.parts:
        if len(part.encode()) > name_max:
            raise OutputRefused(f"{flag} {out}: a folder name of {len(part.encode())} bytes is too long here (at "
                                f"most {name_max})")
    if len(absolute.name.encode()) + NAME_SLACK > name_max:
        raise OutputRefused(f"{flag} {out}: a name of {len(absolute.name.encode())} bytes is too long here (at most "
                            f"{name_max - NAME_SLACK}, leaving room for the temporary names it is written under)")


def read_json_object(path: Path) -> dict | None:
    """The JSON object in `path`, or None if there is none (missing, unreadable or not an object)."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def process_running(pid: int) -> bool:
    """Whether a process of that id lives (one that owns a temporary output is not to be cleaned up under it)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def temporary_name(path: Path) -> Path:
    """Where `path` is written before it is renamed into place: `.NAME.tmp-PID` beside it (hidden, and the pid says
    whether the writer still runs)."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary path to write `path` through: renamed onto `path` when the block ends, removed if it raises, so
    `path` is never half written and an old one stays until the new one is whole."""
    tmp = temporary_name(path)
    try:
        yield tmp
    except BaseException:
        if tmp.is_dir():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write a whole file atomically (atomic_path)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data) if isinstance(data, bytes) else tmp.write_text(data)


def write_json_atomic(path: Path, data) -> None:
    """JSON as every output of the project writes it (indent 1, sorted keys, a final newline), atomically."""
    write_atomic(path, json.dumps(data, indent=1, sort_keys=True) + "\n")


def files_under(root: Path) -> list[str]:
    """Every file (and symlink) below `root`, as sorted paths relative to it."""
    root = Path(root)
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_symlink() or p.is_file())


def keep_foreign_files(old: Path, new: Path, ours: Callable[[str], bool], flag: str = "--out") -> list[str]:
    """Before the whole `new` build replaces `old` (a rebuild in place), copy into it the files of `old` its build
    did not write (`ours(relative path)` False: the user's notes, a README of theirs), so that a rebuild never
    deletes them; returns their relative paths. Copies, not moves: until the swap the originals stay in `old`.
    One whose path the new build writes is refused, naming it, before anything changes."""
    foreign = [name for name in files_under(old) if not ours(name)]
    clash = [name for name in foreign if (new / name).exists() or (new / name).is_symlink()]
    if clash:
        raise OutputRefused(f"{flag} {old}: holds {', '.join(clash[:5])}, which this build did not write before "
                            "and writes now; move it out of the folder and rerun (nothing was replaced)")
    for name in foreign:
        target = new / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(old / name, target, follow_symlinks=False)
    return foreign


def foreign_note(out: Path, kept: list[str]) -> str:
    """The line a rebuild prints when it kept files of the user's."""
    shown = ", ".join(kept[:8]) + (f" and {len(kept) - 8} more" if len(kept) > 8 else "")
    return f"{out}: kept {len(kept)} file(s) it did not write (yours): {shown}"
