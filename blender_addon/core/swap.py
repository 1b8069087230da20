"""Replacing an output folder atomically, under an OS file lock, with a journal that survives a crash at any step.

This is the pack-commit protocol of docs/template-pack.md; the runtime implements the same protocol in
cnos_runtime/pack_commit.py (the two never import each other), and tests/runtime/test_pack_contract.py holds
both to the same file names and journal.

Writers hold `OutputLock(out_dir)` (a `.NAME.lock` file beside the folder) from reading the old folder to the
commit, so two runs into one folder are serialised and none overwrites the other's work. The new folder is
written into a hidden `.NAME.partial-*` sibling; `commit` then runs these steps:

1. write the journal `.NAME.journal` naming the new and the old sibling: from here the commit is decided;
2. rename the folder to `.NAME.previous-*`;  3. rename the new sibling to the folder;
4. delete the previous folder;  5. delete the journal.

`recover` (run by the lock holder before anything else) rolls an interrupted commit forward from its journal.
Without a journal a `.previous-*` folder is a leftover and is deleted, never put back: no old folder comes back.
Partial siblings of processes that no longer exist are deleted.
"""

import json
import os
import shutil
import tempfile
import time
import uuid
from pathlib import Path

from filelock import FileLock, Timeout

from .errors import InputError
from .steps import Progress

_held: set[Path] = set()


def lock_path(out_dir: Path) -> Path:
    return out_dir.parent / f".{out_dir.name}.lock"


def journal_path(out_dir: Path) -> Path:
    return out_dir.parent / f".{out_dir.name}.journal"


class OutputLock:
    """The OS lock of one output folder; `acquire(wait=False)` says whether it was free. Released by the OS
    when the process dies, so a killed run never blocks the next one."""

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir).absolute()
        self.path = lock_path(self.out_dir)
        self._lock = FileLock(self.path)

    def acquire(self, wait: bool = True) -> bool:
        """Take the lock (waiting for it when `wait`), then recover an interrupted commit; False when not free."""
        self.out_dir.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire(timeout=-1 if wait else 0)
        except Timeout:
            return False
        _held.add(self.out_dir)
        try:
            recover(self.out_dir)
        except BaseException:
            self.release()
            raise
        return True

    def release(self) -> None:
        _held.discard(self.out_dir)
        self._lock.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc_info):
        self.release()


def acquire_steps(lock: OutputLock, total: int):
    """Generator: take the lock, yielding a Progress that says whose turn it is while another run holds it."""
    message = f"waiting for another run writing {lock.out_dir} to finish (lock file {lock.path})"
    while not lock.acquire(wait=False):
        yield Progress(0, total, message)
        time.sleep(0.25)


def check_writable(out_dir: Path) -> None:
    """InputError naming out_dir when it cannot be written: a parent that is a file, or a read-only place.
    Tried by writing a probe file, so that it holds for root and read-only mounts too."""
    existing = Path(out_dir).absolute().parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"{out_dir}: cannot be written, {existing} is a file, not a folder")
    try:
        handle, probe = tempfile.mkstemp(prefix=".cnos-write-probe-", dir=existing)
    except OSError as error:
        raise InputError(f"{out_dir}: cannot be written, {existing} is not writable ({error.strerror})") from None
    os.close(handle)
    os.unlink(probe)


def new_temporary(out_dir: Path) -> Path:
    """The path (not yet created) of a fresh temporary sibling of out_dir."""
    return out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def start_empty(out_dir: Path) -> Path:
    """A new, empty temporary sibling folder of out_dir."""
    tmp = new_temporary(out_dir)
    tmp.mkdir()
    return tmp


def recover(out_dir: Path) -> None:
    """Finish a commit that a crash interrupted (its journal says how far it is decided), then delete leftovers:
    previous folders and the partial siblings of processes that no longer exist."""
    journal = journal_path(out_dir)
    if journal.is_file():
        try:
            state = json.loads(journal.read_text())
            new, old = out_dir.parent / state["new"], out_dir.parent / state["old"]
            if new.parent != out_dir.parent or not new.name.startswith(f".{out_dir.name}.partial-") or \
                    old.parent != out_dir.parent or not old.name.startswith(f".{out_dir.name}.previous-"):
                raise ValueError(f"it names {state['new']!r} and {state['old']!r}, not siblings of the folder")
        except (ValueError, KeyError, TypeError) as error:
            raise InputError(f"{journal}: unreadable commit journal ({error}); check {out_dir} and delete the "
                             "journal") from None
        if new.is_dir():
            if out_dir.exists() and not old.exists():
                os.rename(out_dir, old)
            if not out_dir.exists():
                os.rename(new, out_dir)
        _remove_tree(old)
        journal.unlink()
    for leftover in out_dir.parent.glob(f".{out_dir.name}.journal.*.tmp"):
        leftover.unlink()
    for previous in out_dir.parent.glob(f".{out_dir.name}.previous-*"):
        _remove_tree(previous)
    for stale in out_dir.parent.glob(f".{out_dir.name}.partial-*"):
        pid = stale.name.rsplit("partial-", 1)[1].split("-")[0]
        if pid.isdigit() and not _process_alive(int(pid)):
            _remove_tree(stale)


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


def commit(tmp: Path, out_dir: Path) -> None:
    """Swap the finished temporary folder into place (the steps above); the caller holds OutputLock(out_dir)."""
    if Path(out_dir).absolute() not in _held:
        raise RuntimeError(f"{out_dir}: commit without holding its OutputLock")
    old = out_dir.parent / f".{out_dir.name}.previous-{uuid.uuid4().hex[:8]}"
    _write_journal(journal_path(out_dir), {"new": tmp.name, "old": old.name})
    if out_dir.exists():
        os.rename(out_dir, old)
    os.rename(tmp, out_dir)
    _remove_tree(old)
    journal_path(out_dir).unlink()


def _write_journal(path: Path, state: dict) -> None:
    """Write the journal durably: a temporary file flushed to disk, renamed into place."""
    temp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with open(temp, "w") as handle:
        json.dump(state, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temp, path)


def discard(tmp: Path) -> None:
    shutil.rmtree(tmp, ignore_errors=True)
