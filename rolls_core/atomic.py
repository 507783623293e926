"""Outputs that appear whole or not at all: write to a temporary name beside the target, then
rename. The project's one home for it; every writer of files and folders goes through here.

* :func:`atomic_file`: an open temporary file, renamed to ``path`` on success;
* :func:`atomic_path`: a temporary *path* with ``path``'s suffix, for writers that take a file
  name (matplotlib's ``savefig``, ``torch.save`` to a name);
* :func:`atomic_dir` / :func:`replace_dir`: a folder (a rosbag2, a report, a cache) built under
  a temporary name and moved into place, replacing an earlier one.

On any error the temporary output is removed and the previous file or folder stays untouched.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


def _default_mode(path: str) -> None:
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, 0o666 & ~umask)  # mkstemp makes 0600


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb", fsync: bool = False):
    """Open a temporary file beside ``path`` for writing; on success rename it to ``path`` with
    the usual file mode (``fsync``: flushed to disk first), on any error remove it. Yields the
    open file object."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        _default_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_path(path: str | Path):
    """Yield a temporary path beside ``path`` with the same suffix (writers that infer the
    format from it); on success it is renamed to ``path``, on any error removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        _default_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def replace_dir(tmp: str | Path, out: str | Path) -> Path:
    """Move the finished folder ``tmp`` to ``out``; an earlier ``out`` is moved aside first and
    removed only after the new one is in place."""
    tmp, out = Path(tmp), Path(out)
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        if old.exists():
            shutil.rmtree(old)
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return out


@contextlib.contextmanager
def atomic_dir(path: str | Path):
    """Yield a fresh empty temporary folder beside ``path``; on success it replaces ``path``
    (:func:`replace_dir`), on any error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        replace_dir(tmp, path)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
