"""Writing output files without losing data: a file of another kind is never replaced unless forced, and every
save is atomic (written to a temporary file in the same directory, fsynced, then renamed over the target), so a
crash or a full disk leaves either the old file or the new one, never half of one. Shared by ``ippc compile -o``,
``ippc leaderboard --out`` and ``ippc compete --transcript``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from planner.errors import UsageError


def check_target(path: Path, is_same_kind: Callable[[Path], bool], kind: str, *, force: bool = False,
                 flag: str = "-o") -> None:
    """``UsageError`` unless ``path`` can receive a new ``kind`` file: its directory exists, it is not a directory,
    and it does not hold a file of another kind (``is_same_kind``) unless ``force``."""
    if path.is_dir():
        raise UsageError(f"{flag} {path} is a directory; give a file name")
    if not path.parent.is_dir():
        state = "is not a directory" if path.parent.exists() else "does not exist"
        raise UsageError(f"{flag} {path}: the directory {path.parent} {state}")
    if path.exists() and not force and not is_same_kind(path):
        raise UsageError(f"{flag} {path} exists and is not {kind}; refusing to replace it (give another name, or "
                         "--force to replace it)")


@contextlib.contextmanager
def atomic_path(path: Path, *, commit_on_error: bool = False) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that go by it pick the same format) to write into.

    When the block ends, the file is fsynced and renamed over ``path`` (the directory is fsynced too); if the block
    raises, the temporary file is removed, or with ``commit_on_error`` still renamed into place (a transcript of a
    failed session is the one worth keeping). An ``OSError`` names ``path``, not the temporary file.
    """
    path = Path(path)
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    os.close(fd)
    temp = Path(name)
    try:
        os.chmod(temp, path.stat().st_mode & 0o777 if path.exists() else 0o644)
        yield temp
    except BaseException:
        if commit_on_error:
            _commit(temp, path)
        else:
            temp.unlink(missing_ok=True)
        raise
    _commit(temp, path)


def _commit(temp: Path, path: Path) -> None:
    """fsync ``temp``, rename it over ``path``, fsync the directory (so the rename itself survives a crash)."""
    try:
        with open(temp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(temp, path)
    except OSError as exc:
        temp.unlink(missing_ok=True)
        raise OSError(exc.errno, exc.strerror, str(path)) from None
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)


@contextlib.contextmanager
def atomic_open(path: Path, mode: str = "w", *, commit_on_error: bool = False, **kwargs: Any) -> Iterator[IO[Any]]:
    """``open(mode)`` on a temporary file that replaces ``path`` when closed (see ``atomic_path``)."""
    with atomic_path(path, commit_on_error=commit_on_error) as temp, open(temp, mode, **kwargs) as stream:
        yield stream


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns ``path``."""
    with atomic_open(path, "w", encoding="utf-8") as stream:
        stream.write(text)
    return path
