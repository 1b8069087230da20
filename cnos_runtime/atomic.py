"""Atomic file output: write to a temporary sibling, then rename into place; a failure leaves nothing."""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import CnosError


def default_mode(directory: bool = False) -> int:
    """The permissions a plain open()/mkdir() would give under the current umask (mkstemp/mkdtemp use 0600/0700)."""
    umask = os.umask(0)
    os.umask(umask)
    return (0o777 if directory else 0o666) & ~umask


FULL_DISK = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
"""What a write gets from a full device, a reached file size limit (`ulimit -f`) or quota."""


def write_error(path: str | Path, reason: str, errno_value: int | None) -> CnosError:
    """The one-line error for a failed write of `path` (which keeps its previous content, if any): the system's
    reason and, for a full disk, that it is one."""
    hint = "; the disk is full or the file size limit (ulimit -f) is reached" if errno_value in FULL_DISK else ""
    kept = f"; the previous {Path(path).name} is unchanged" if Path(path).exists() else ""
    return CnosError(f"{path}: cannot be written ({reason}{hint}){kept}")


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path next to `path`; on success it is renamed to `path` with normal permissions,
    on any exception (Ctrl-C included) it is deleted and `path` keeps its previous content. An OSError of the
    write (a full disk) becomes write_error's CnosError naming `path`, not the temporary file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(handle)
    temp = Path(temp_name)
    try:
        yield temp
        os.chmod(temp, default_mode())
        os.replace(temp, path)
    except OSError as error:
        raise write_error(path, error.strerror or str(error), error.errno) from None
    finally:
        temp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as temp:
        temp.write_bytes(data)
    return Path(path)


def check_writable(path: str | Path, folder: bool = False) -> Path:
    """CnosError naming `path` when it cannot be written, before any work: an existing entry of the other kind
    (a folder for a file, a file for a folder), a parent that is a file, or a read-only place. Tried by writing
    a probe file in the nearest existing folder above, so that it holds for root and read-only mounts too."""
    path = Path(path)
    if path.exists() and path.is_dir() != folder:
        raise CnosError(f"{path}: cannot be written, it exists and is {'not ' if folder else ''}a folder")
    existing = path.absolute().parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise CnosError(f"{path}: cannot be written, {existing} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".cnos-write-probe-", dir=existing)
    except OSError as error:
        raise CnosError(f"{path}: cannot be written, {existing} is not writable ({error.strerror})") from None
    os.close(handle)
    os.unlink(probe)
    return path
