"""Run folders: ``manifest.json`` plus one MCAP episode file per (method, scene, seed).

:class:`RunWriter` makes the folder, keeps its manifest (what made the run) and hands out
one :class:`~hyplan.recording.writer.EpisodeWriter` per episode, named by
:func:`~hyplan.recording.names.episode_filename`.

One writer at a time: a :class:`RunWriter` holds an exclusive lock on the folder's
``.lock`` file (``flock``) from its creation until :meth:`RunWriter.close`, so a second run
into the same folder, from another process, is refused by name (:class:`RunLockedError`)
instead of writing over the first run's episodes. The operating system drops the lock when
its process ends, however it ends (a ``kill -9`` leaves no stale lock). Writers in the same
process share the lock (the demo and the evaluation open the run once per method), and
:meth:`RunWriter.attach` (the evaluation's worker processes, which the lock holder starts)
takes none.
"""

from __future__ import annotations

import fcntl
import json
import os
import shlex
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from hyplan.recording import schemas as sc
from hyplan.recording.names import episode_filename
from hyplan.recording.writer import PART_SUFFIX, EpisodeWriter, _jsonable

LOCK_FILE = ".lock"


class RunLockedError(RuntimeError):
    """Another process is writing into the run folder."""


class ManifestError(ValueError):
    """A run folder's ``manifest.json`` that cannot be read."""


_HELD: dict[Path, list[Any]] = {}
"""Run folders this process has locked: resolved path -> [open lock file, holders]."""


def acquire_run_lock(run_dir: str | os.PathLike[str]) -> Path:
    """Lock ``run_dir`` (created if missing) for this process; see the module docstring.

    Returns the key to pass to :func:`release_run_lock`. Raises :class:`RunLockedError`
    naming the holder (pid and command) when another process has it.
    """
    folder = Path(run_dir)
    folder.mkdir(parents=True, exist_ok=True)
    key = folder.resolve()
    if key in _HELD:
        _HELD[key][1] += 1
        return key
    f = open(key / LOCK_FILE, "a+")  # noqa: SIM115 - held open while the lock is held
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "another process"
        f.close()
        raise RunLockedError(
            f"run folder {folder} is in use by {holder}; wait for that run to finish, "
            "or write to another --out") from None  # fmt: skip
    f.seek(0)
    f.truncate()
    f.write(f"pid {os.getpid()} ({shlex.join(sys.argv)})\n")
    f.flush()
    _HELD[key] = [f, 1]
    _recover_parts(key)
    return key


def release_run_lock(key: Path) -> None:
    """Drop one hold of :func:`acquire_run_lock`; the last one unlocks the folder."""
    held = _HELD.get(key)
    if held is None:
        return
    held[1] -= 1
    if held[1] <= 0:
        del _HELD[key]
        held[0].close()  # closing the file releases the flock


@contextmanager
def run_lock(run_dir: str | os.PathLike[str]) -> Iterator[Path]:
    """``with run_lock(folder):`` holds the folder's lock for the block."""
    key = acquire_run_lock(run_dir)
    try:
        yield key
    finally:
        release_run_lock(key)


def _recover_parts(folder: Path) -> None:
    """Episode part files left by a process that died (only the lock holder writes, so
    every part file is stale once the lock is taken): each takes its ``.mcap`` name, where
    the reader reports it truncated and a resumed run runs it again, unless a file of that
    name exists (then the part is removed)."""
    for part in folder.glob(f".*.mcap.*{PART_SUFFIX}"):
        name = part.name[1:].rsplit(".", 2)[0]  # ".<name>.mcap.<pid>.part" -> "<name>.mcap"
        final = folder / name
        try:
            if final.exists():
                part.unlink()
            else:
                os.replace(part, final)
        except OSError:
            continue


def read_manifest_file(path: Path) -> dict[str, Any]:
    """A manifest file's JSON object, or :class:`ManifestError` naming the file."""
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ManifestError(f"{path} is not valid JSON ({err.msg}, line {err.lineno}): "
                            "repair it or move it away") from None  # fmt: skip
    except UnicodeDecodeError:
        raise ManifestError(f"{path} is not a text file: repair it or move it away") from None
    if not isinstance(data, dict):
        raise ManifestError(f"{path} holds no JSON object: repair it or move it away")
    return data


class RunWriter:
    """A run folder: ``manifest.json`` plus one MCAP file per episode.

    Args:
        run_dir: folder to create.
        manifest: what made the run (config, code_version, methods, split, ...; optional
            ``training_days`` {method: days}); ``created`` (UTC, ISO 8601), ``command`` and
            ``schema_version`` are added when absent.
        exist_ok: allow a folder that exists (to add episodes to a run); the manifest is
            then updated, not replaced.

    Raises:
        RunLockedError: another process writes into ``run_dir``.
        ManifestError: ``run_dir`` holds a manifest that does not read.
    """

    MANIFEST = "manifest.json"

    def __init__(self, run_dir: str | os.PathLike[str], manifest: Mapping[str, Any], *,
                 exist_ok: bool = False, **writer_options: Any) -> None:
        self.run_dir = Path(run_dir)
        self._lock: Path | None = None
        self.run_dir.mkdir(parents=True, exist_ok=exist_ok)
        self._lock = acquire_run_lock(self.run_dir)
        old: dict[str, Any] = {}
        try:
            if (self.run_dir / self.MANIFEST).exists():
                old = read_manifest_file(self.run_dir / self.MANIFEST)
        except BaseException:
            self.close()
            raise
        self.manifest: dict[str, Any] = {
            "schema_version": sc.SCHEMA_VERSION,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": shlex.join(sys.argv),
            **old, **_jsonable(dict(manifest)),
        }
        self._writer_options = writer_options
        self._write_manifest()

    @classmethod
    def attach(cls, run_dir: str | os.PathLike[str], **writer_options: Any) -> RunWriter:
        """A writer of episodes into an existing run folder that leaves its manifest alone
        (the parallel evaluation's workers: the parent process keeps the manifest)."""
        self = cls.__new__(cls)
        self.run_dir = Path(run_dir)
        self._lock = None
        if not (self.run_dir / self.MANIFEST).exists():
            raise FileNotFoundError(f"{self.run_dir} holds no {self.MANIFEST}")
        self.manifest = read_manifest_file(self.run_dir / self.MANIFEST)
        self._writer_options = writer_options
        return self

    def close(self) -> None:
        """Release the folder's lock (the writer may still be read, not written)."""
        if getattr(self, "_lock", None) is not None:
            release_run_lock(self._lock)
            self._lock = None

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def _write_manifest(self) -> None:
        # Write then rename, so a reader never sees half a manifest.
        tmp = self.run_dir / (self.MANIFEST + ".tmp")
        tmp.write_text(json.dumps(self.manifest, indent=2, sort_keys=True))
        os.replace(tmp, self.run_dir / self.MANIFEST)

    def update_manifest(self, updates: Mapping[str, Any]) -> None:
        """Add or replace manifest keys (e.g. ``training_days`` once known)."""
        self.manifest.update(_jsonable(dict(updates)))
        self._write_manifest()

    def path_for(self, method: str, scene_id: str, seed: int) -> Path:
        return self.run_dir / episode_filename(method, scene_id, seed)

    def episode(self, meta: Mapping[str, Any], *, overwrite: bool = False) -> EpisodeWriter:
        """An :class:`EpisodeWriter` for ``meta`` in this run; the file name comes from meta.

        ``code_version`` and ``config`` default to the manifest's.
        """
        full = {"code_version": self.manifest.get("code_version", "unknown"),
                "config": self.manifest.get("config", {}), **meta}
        path = self.path_for(str(full["method"]), str(full["scene_id"]), int(full["seed"]))
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists")
        return EpisodeWriter(path, full, **self._writer_options)


__all__ = [
    "LOCK_FILE",
    "ManifestError",
    "RunLockedError",
    "RunWriter",
    "acquire_run_lock",
    "read_manifest_file",
    "release_run_lock",
    "run_lock",
]
