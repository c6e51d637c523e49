"""Atomic file writes: a temp file in the same folder, renamed over the target only on success.

Every output goes through here, so a crash never leaves a half-written file and
a stage can be rerun alone. It sits at the bottom of the layers (only the
standard library and :mod:`errors`), so readers, writers and the workspace can all use it.
A folder that cannot take a file (an existing file in its place, no permission) is the
user's to fix: it ends in a :class:`UserError` naming the path, before anything is written.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

from ..errors import UserError


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _read_umask()
"""Read once at import: os.umask can only be read by setting it, which would race with threads later."""


def _cannot_write(path: Path, e: OSError) -> UserError:
    if isinstance(e, (FileExistsError, NotADirectoryError)):
        return UserError(f"{path}: cannot write there: {e.filename or path} is not a folder")
    return UserError(f"{path}: cannot write there ({e.strerror})")


def output_folder(path: str | os.PathLike) -> Path:
    """``path`` as a folder that exists and takes new files, made if needed; a :class:`UserError` otherwise.

    Writing a probe file is the one test that holds for every reason a write fails (mode bits, a
    read-only mount, ACLs), so a stage finds out before its work, not when it saves the result.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".write-test.")
    except OSError as e:
        raise _cannot_write(path, e) from None
    os.close(fd)
    os.unlink(probe)
    return path


def _temp_file_beside(path: Path, suffix: str = ".tmp") -> tuple[int, str]:
    """A new hidden file in ``path``'s folder (the usual permissions, not mkstemp's 0600): its fd and name."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    except OSError as e:
        raise _cannot_write(path, e) from None
    os.fchmod(fd, 0o666 & ~_UMASK)
    return fd, tmp


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb") -> Iterator:
    """Open a temp file next to ``path``; rename it over ``path`` only on success."""
    path = Path(path)
    fd, tmp = _temp_file_beside(path)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temp path next to ``path`` for libraries that write by file name (imageio, Open3D)."""
    path = Path(path)
    fd, name = _temp_file_beside(path, f".tmp{path.suffix}")  # the library picks its format by the suffix
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def json_safe(data):
    """``data`` with every NaN or infinite float as None: JSON has no such numbers, and Python's ``NaN`` token
    breaks strict readers (JavaScript's ``JSON.parse``, jq), so a value that is not a number is written as null."""
    if isinstance(data, float):
        return data if data == data and abs(data) != float("inf") else None
    if isinstance(data, dict):
        return {k: json_safe(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [json_safe(v) for v in data]
    return data


def write_json(path: str | os.PathLike, data) -> None:
    """Write ``data`` as indented, standard JSON (non-finite floats as null, :func:`json_safe`), atomically."""
    with atomic_write(path, "w") as f:
        json.dump(json_safe(data), f, indent=2, allow_nan=False)
        f.write("\n")


def remove_path(path: str | os.PathLike) -> None:
    """Remove a file or a folder tree; nothing when it is absent."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


class StagedFolder:
    """A stage's output folder, written whole beside the old one and swapped in when the stage completes.

    Readers then see the previous run's outputs or this run's, never a mix, and nothing a previous run wrote
    that this one did not (a ``--no-dense`` run keeps no interior points, a ``--masks`` run no click masks).
    The outputs go to :attr:`path`, a hidden folder next to ``folder``; :meth:`publish` moves the old folder
    aside, moves this one in and deletes the old. A crash between the two moves leaves no folder, which reads
    as "not run", and the hidden leftovers are cleared by the next run. A failed run's partial outputs stay in
    :attr:`path` (an error message may point the user at them) until the stage runs again. Whatever describes the
    outputs (a stage's record: :meth:`~decoupled_gaussian.workspace.Workspace.publish_stage`) is written into
    :attr:`path` too, before :meth:`publish`, so that it moves in with them.
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.path = self.folder.with_name(f".{self.folder.name}.partial")
        self._retired = self.folder.with_name(f".{self.folder.name}.old")
        for leftover in (self.path, self._retired):
            remove_path(leftover)
        output_folder(self.path)

    def publish(self, derived: tuple[Path, ...] = ()) -> Path:
        """Swap the staged outputs in; first remove ``derived``, what later stages made from the old ones (a crash
        then leaves the old outputs without them, never new outputs beside them). Returns the folder."""
        for path in derived:
            remove_path(path)
        if self.folder.exists():
            os.replace(self.folder, self._retired)
        os.replace(self.path, self.folder)
        remove_path(self._retired)
        return self.folder


class StagedOutputs:
    """A stage's named outputs in a folder that may hold other files too, written in a hidden folder inside it and
    moved in when the stage completes.

    For a folder the user shares (``dgs simulate --out .``, a workspace folder that also keeps a config), where a
    :class:`StagedFolder` would take the user's files with it: only the entries in ``names`` are replaced, and
    all of them, so nothing of a previous run stays beside this one's. Several entries cannot move at once, so
    the last name marks a complete set: :meth:`publish` removes it first and moves it in last. A crash leaves the
    previous set, a set without its marker (a run that did not finish), or this run's set; the hidden folder a
    crash leaves is cleared by the next run.
    """

    def __init__(self, folder: str | os.PathLike, names: tuple[str, ...], stage: str):
        self.folder = output_folder(folder)
        self.names = tuple(names)
        self.path = self.staging(self.folder, stage)
        remove_path(self.path)
        output_folder(self.path)

    @staticmethod
    def staging(folder: str | os.PathLike, stage: str) -> Path:
        """Where ``stage`` writes its outputs for ``folder`` until it publishes them."""
        return Path(folder) / f".{stage}.partial"

    def publish(self) -> Path:
        """The previous outputs out (the marker first), this run's in (the marker last); returns the folder."""
        for name in reversed(self.names):
            remove_path(self.folder / name)
        for name in self.names:
            if (self.path / name).exists():
                os.replace(self.path / name, self.folder / name)
        remove_path(self.path)
        return self.folder
