"""The pack-commit protocol of docs/template-pack.md ("Writing"): an OS lock, a journal, crash recovery.

The add-on follows the same protocol with its own code (blender_addon/core/swap.py); the two sides share only
the file names and the journal format, which tests/runtime/test_pack_contract.py holds them to. For a pack
folder NAME:

- `.NAME.lock` beside it is the OS lock (filelock), held by a writer from reading the old pack to the commit;
- the new pack is written into `.NAME.partial-PID-HEX`;
- `commit` writes `.NAME.journal` (JSON {"new": ".NAME.partial-...", "old": ".NAME.previous-..."}, durably
  through `.NAME.journal.PID.tmp`), renames the pack to the "old" name, the new folder to NAME, deletes the old
  copy, then the journal;
- `recover`, run by every lock holder first, rolls an interrupted commit forward from its journal, deletes
  `.previous-*` folders without a journal (never putting one back), and the partial folders of dead processes.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import uuid
from pathlib import Path

from filelock import FileLock, Timeout

from .atomic import default_mode
from .errors import CnosError

_held: set[Path] = set()


def lock_path(out: Path) -> Path:
    return out.parent / f".{out.name}.lock"


def journal_path(out: Path) -> Path:
    return out.parent / f".{out.name}.journal"


class PackLock:
    """The OS lock of one pack folder; released by the OS when the process dies, so a killed run never blocks
    the next one. Taking it recovers an interrupted commit."""

    def __init__(self, out: str | Path):
        self.out = Path(out).absolute()
        self.path = lock_path(self.out)
        self._lock = FileLock(self.path)

    def acquire(self, wait: bool = True) -> bool:
        """Take the lock (waiting for it when `wait`), then `recover`; False when `wait` is off and it is held."""
        self.out.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire(timeout=-1 if wait else 0)
        except Timeout:
            return False
        _held.add(self.out)
        try:
            recover(self.out)
        except BaseException:
            self.release()
            raise
        return True

    def release(self) -> None:
        _held.discard(self.out)
        self._lock.release()

    def __enter__(self) -> PackLock:
        if not self.acquire(wait=False):
            print(f"waiting for another run writing {self.out} to finish (lock file {self.path})", file=sys.stderr)
            self.acquire()
        return self

    def __exit__(self, *exc_info) -> None:
        self.release()


def start_empty(out: Path) -> Path:
    """A new, empty temporary sibling folder of `out`, with the permissions of a plain mkdir."""
    temp = out.parent / f".{out.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    temp.mkdir(mode=default_mode(directory=True))
    return temp


def commit(temp: Path, out: Path) -> None:
    """Swap the finished temporary folder into place (the steps above); the caller holds PackLock(out)."""
    out = Path(out).absolute()
    if out not in _held:
        raise RuntimeError(f"{out}: commit without holding its PackLock")
    old = out.parent / f".{out.name}.previous-{uuid.uuid4().hex[:8]}"
    _write_journal(journal_path(out), {"new": Path(temp).name, "old": old.name})
    if out.exists():
        os.rename(out, old)
    os.rename(temp, out)
    _remove_tree(old)
    journal_path(out).unlink()


def discard(temp: Path) -> None:
    shutil.rmtree(temp, ignore_errors=True)


def recover(out: Path) -> None:
    """Finish a commit that a crash interrupted, then delete leftovers (see the module docstring)."""
    journal = journal_path(out)
    if journal.is_file():
        new, old = _read_journal(journal, out)
        if new.is_dir():
            if out.exists() and not old.exists():
                os.rename(out, old)
            if not out.exists():
                os.rename(new, out)
        _remove_tree(old)
        journal.unlink()
    for leftover in out.parent.glob(f".{out.name}.journal.*.tmp"):
        leftover.unlink()
    for previous in out.parent.glob(f".{out.name}.previous-*"):
        _remove_tree(previous)
    for stale in out.parent.glob(f".{out.name}.partial-*"):
        pid = stale.name.rsplit("partial-", 1)[1].split("-")[0]
        if pid.isdigit() and not _process_alive(int(pid)):
            _remove_tree(stale)


def _read_journal(journal: Path, out: Path) -> tuple[Path, Path]:
    """The journal's new and old folders; CnosError unless both are this pack's partial/previous siblings."""
    try:
        state = json.loads(journal.read_text())
        new, old = out.parent / state["new"], out.parent / state["old"]
        if new.parent != out.parent or not new.name.startswith(f".{out.name}.partial-") or \
                old.parent != out.parent or not old.name.startswith(f".{out.name}.previous-"):
            raise ValueError(f"it names {state['new']!r} and {state['old']!r}, not siblings of the folder")
    except (ValueError, KeyError, TypeError) as error:
        raise CnosError(f"{journal}: unreadable commit journal ({error}); check {out} and delete the "
                        "journal") from None
    return new, old


def _write_journal(path: Path, state: dict) -> None:
    """Write the journal durably: a temporary file flushed to disk, renamed into place."""
    temp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(temp, "w") as handle:
        json.dump(state, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temp, path)


def _remove_tree(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
