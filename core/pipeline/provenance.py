"""What a step read and what it left: one rule for when a step that writes files runs again.

Two kinds of step follow it: `run`'s stages (records in run.json) and reconstruct's inner steps
(one record per step in WORKDIR/.stages/). A step's key is a digest of everything it reads: options,
the contents of its input files (never their paths or times, so that a work folder moved or copied
elsewhere resumes where it was), and what the step before it made. A step is current when its record
holds the same key and its outputs are there (and, where asked, hold what it left: `check_outputs`);
a current step is skipped, any other runs and is recorded once its outputs are written, never before.

Each record also gets a run id, new every time the step runs. A later step that chains on
`chain_key(record)` rather than on the key alone runs again whenever this one ran again, even with
the same inputs (its record lost, or an output removed), since the new outputs may differ from the
ones the later step was made from.

File contents are hashed once: `file_digest` keeps each digest with the file's size and modification
time in a cache the caller stores (run.json's input_digests), and reuses it while those stay the same.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Protocol

from ..io.atomic import atomic_write

KEY_CHARS = 32  # of a key's sha256: 128 bits


def digest(*parts: object) -> str:
    """The key of `parts`: a sha256 of them as JSON (keys sorted; what JSON cannot hold, as its str)."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:KEY_CHARS]


def file_digest(path: str | os.PathLike[str], cache: dict | None = None) -> str:
    """The sha256 of a file's contents. With a `cache` ({resolved path: [size, mtime_ns, digest]}), a digest
    is reused while the file's size and modification time stay what they were, and a new one is kept there."""
    path = Path(path)
    info = path.stat()
    where = str(path.resolve())
    known = cache.get(where) if cache is not None else None
    # (A digest of another length is an older run.json's, cut short: made again, whole.)
    if known and known[0] == info.st_size and known[1] == info.st_mtime_ns and len(str(known[2])) == 64:
        return str(known[2])
    h = hashlib.sha256()  # hardware-accelerated here: 3x blake2b
    with open(path, "rb") as handle:
        while chunk := handle.read(1 << 22):
            h.update(chunk)
    if cache is not None:
        cache[where] = [info.st_size, info.st_mtime_ns, h.hexdigest()]
    return h.hexdigest()


def content_stamp(paths: Iterable[Path], cache: dict | None = None) -> list:
    """What files and folders hold: per path, (name below it, file_digest) of each file in it ("" for a file
    itself), so the stamp does not change with where they are or when they were written."""
    out = []
    for path in paths:
        files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path]
        out.append([(f.relative_to(path).as_posix() if path.is_dir() else "", file_digest(f, cache))
                    for f in files])  # fmt: skip
    return out


def portable(command: Sequence[str], places: dict[str, Path]) -> list[str]:
    """`command` with each of `places` written as its name (a key holds no paths: contents are in the stamp)."""
    prefixes = sorted(((str(path), name) for name, path in places.items()), key=lambda p: -len(p[0]))
    out = []
    for arg in command:
        for prefix, name in prefixes:
            if arg == prefix or arg.startswith(prefix + "/"):
                arg = name + arg[len(prefix) :]
                break
        out.append(arg)
    return out


def chain_key(record: dict) -> str:
    """What a later step chains on: this step's key and the run that made its outputs (see the module docstring).
    A record from before run ids chains on its key alone, so that old work folders resume."""
    return digest({"key": record["key"], "run": record["run"]}) if "run" in record else str(record["key"])


# --- Where records are kept ------------------------------------------------------------------------


class Records(Protocol):
    def get(self, name: str) -> dict | None: ...

    def put(self, name: str, record: dict) -> None: ...

    def drop(self, name: str) -> None: ...


class FolderRecords:
    """One JSON file per step in a folder, each written atomically (reconstruct's .stages/)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def _path(self, name: str) -> Path:
        return self.folder / f"{name}.json"

    def get(self, name: str) -> dict | None:
        try:
            record = json.loads(self._path(name).read_text())
        except (OSError, ValueError):
            return None
        return record if isinstance(record, dict) else None

    def put(self, name: str, record: dict) -> None:
        with atomic_write(self._path(name), "w") as handle:
            json.dump(record, handle, default=str)

    def drop(self, name: str) -> None:
        self._path(name).unlink(missing_ok=True)


class DictRecords:
    """The entries of a dict that its owner saves when it chooses (run.json's "stages")."""

    def __init__(self, records: dict) -> None:
        self.records = records

    def get(self, name: str) -> dict | None:
        record = self.records.get(name)
        return record if isinstance(record, dict) else None

    def put(self, name: str, record: dict) -> None:
        self.records[name] = record

    def drop(self, name: str) -> None:
        self.records.pop(name, None)


# --- The rule --------------------------------------------------------------------------------------


class Steps:
    """Which steps are current, and the record of each one that finishes. `digests` is file_digest's cache."""

    def __init__(self, records: Records, digests: dict | None = None) -> None:
        self.records = records
        self.digests = digests

    def outputs_digest(self, outputs: Iterable[Path]) -> str:
        """What the outputs there are hold."""
        return digest(content_stamp([p for p in outputs if p.exists()], self.digests))

    def last(self, name: str) -> dict:
        """The record of the last finished run of step `name`, whatever its key was ({} if none)."""
        return dict(self.records.get(name) or {})

    def current(self, name: str, key: str, outputs: Sequence[Path] = (), check_outputs: bool = False) -> dict | None:
        """The record of step `name` when it finished with `key` and its `outputs` are all there (with
        `check_outputs`, holding what it left); None when it must run."""
        record = self.records.get(name)
        if record is None or record.get("key") != key or not all(p.exists() for p in outputs):
            return None
        if check_outputs and record.get("outputs") != self.outputs_digest(outputs):
            return None
        return record

    def forget(self, name: str) -> None:
        self.records.drop(name)

    def record(self, name: str, key: str, outputs: Sequence[Path] = (), check_outputs: bool = False,
               **extra: object) -> dict:  # fmt: skip
        """Record that step `name` finished with `key` (call it once its outputs are written), with a new run id."""
        record: dict = {"key": key, "run": uuid.uuid4().hex, **extra}
        if check_outputs:
            record["outputs"] = self.outputs_digest(outputs)
        self.records.put(name, record)
        return record

    def run(self, name: str, key: str, outputs: Sequence[Path], fn: Callable[[], dict],
            check_outputs: bool = False) -> tuple[dict, bool]:  # fmt: skip
        """Run `fn` unless step `name` is current; (its record, whether it ran). What `fn` returns is kept in
        the record beside the key. The old record goes before `fn` starts, so a step interrupted half-way is
        not taken for finished."""
        record = self.current(name, key, outputs, check_outputs)
        if record is not None:
            return record, False
        self.forget(name)
        return self.record(name, key, outputs, check_outputs, **fn()), True


__all__ = ["DictRecords", "FolderRecords", "Records", "Steps", "chain_key", "content_stamp", "digest", "file_digest",
           "portable"]
