"""Writing files whole, and saying why a write failed: the file size limit (`ulimit -f`) or a full device.

Both look alike to a program: writes fail with EFBIG or ENOSPC, and a writer in C (Cycles) may leave a
truncated file without reporting it. Python ignores SIGXFSZ, so a write past the limit is an OSError here.
"""

import errno
import os
import shutil
from pathlib import Path

try:
    import resource
except ImportError:  # Windows has no file size limit to ask about
    resource = None

from .errors import InputError

FULL = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
LOW_SPACE = 1 << 20
"""Free bytes below which a device counts as full."""


def size_limit() -> int | None:
    """The process's file size limit in bytes (`ulimit -f`), None when there is none."""
    if resource is None:
        return None
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    return None if limit == resource.RLIM_INFINITY else limit


def write_cause(path) -> str:
    """The likely reason the file at `path` came out short: 'the file size limit ... is reached', 'no space
    left on the device', or '' when neither holds."""
    path = Path(path)
    limit = size_limit()
    try:
        size = path.stat().st_size if path.is_file() else 0
    except OSError:
        size = 0
    if limit is not None and size >= limit:
        return f"the file size limit (ulimit -f) of {limit} bytes is reached"
    folder = path if path.is_dir() else path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return ""
    return "no space left on the device" if free < LOW_SPACE else ""


def write_atomic(path, *chunks: bytes) -> Path:
    """Write the bytes to `path` through a temporary sibling file and a rename; a failed write (a full disk)
    removes the temporary file and raises os_error's InputError naming `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as handle:
            for chunk in chunks:
                handle.write(chunk)
        os.replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise os_error(error, path) from None
    return path


def os_error(error: OSError, path=None) -> InputError:
    """A one-line InputError for an OSError: the file (the error's, else `path`) and the system's reason; a
    write that failed for a full device, a quota or the file size limit says that the file cannot be written."""
    filename = error.filename or path
    where = f"{filename}: " if filename else ""
    reason = error.strerror or str(error)
    if error.errno not in FULL:
        return InputError(f"{where}{reason}")
    if error.errno == errno.EFBIG:
        limit = size_limit()
        reason += f"; the file size limit (ulimit -f){f' of {limit} bytes' if limit else ''} is reached"
    return InputError(f"{where}cannot be written ({reason})")
