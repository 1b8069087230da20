"""Ctrl-C in the headless commands. A KeyboardInterrupt raised inside Blender's own Python (Cycles' callbacks,
which also run between renders when render settings change, or an operator's wrapper) is swallowed by Blender:
the run then goes on, or fails later with a confusing error. So SIGINT is recorded by a handler of our own: in
our code it raises KeyboardInterrupt at once, as Python's default does; during a render, or while Blender's own
Python runs, it is only recorded, and raised as KeyboardInterrupt on entering or leaving the next render."""

import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

_OUR_PACKAGE = str(Path(__file__).resolve().parents[1])


class _State:
    installed = False
    rendering = False
    pending = False
    blender_scripts: tuple[str, ...] = ()


def _blender_scripts() -> tuple[str, ...]:
    """Blender's bundled scripts folder (Cycles, the importers, bpy.ops) as given and resolved, once bpy is
    imported."""
    if not _State.blender_scripts and (bpy := sys.modules.get("bpy")) is not None:
        scripts = bpy.utils.system_resource("SCRIPTS")
        _State.blender_scripts = (scripts, str(Path(scripts).resolve()))
    return _State.blender_scripts


def in_blender_code(frame) -> bool:
    """Whether `frame` or one of its callers is Blender's own Python (and not this package)."""
    scripts = _blender_scripts()
    while scripts and frame is not None:
        filename = frame.f_code.co_filename
        if filename.startswith(scripts) and not filename.startswith(_OUR_PACKAGE):
            return True
        frame = frame.f_back
    return False


def _record(signum, frame) -> None:
    if _State.rendering or in_blender_code(frame):
        _State.pending = True
        return
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigint_recorded() -> Iterator[None]:
    """Install the handler for the duration of a command (main thread), then give the previous one back.
    A SIGINT that is ignored (a background or nohup job) stays ignored."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        yield
        return
    previous = signal.signal(signal.SIGINT, _record)
    _State.installed, _State.pending = True, False
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        _State.installed = _State.pending = False


def _raise_pending() -> None:
    if _State.pending:
        _State.pending = False
        raise KeyboardInterrupt


@contextlib.contextmanager
def during_render() -> Iterator[None]:
    """Around one render: a SIGINT recorded before it is raised at once; one inside is recorded and raised as
    KeyboardInterrupt once the render is over (whatever the render itself ended with). Without sigint_recorded
    (the UI) it changes nothing."""
    if not _State.installed:
        yield
        return
    _raise_pending()
    _State.rendering = True
    try:
        yield
    finally:
        _State.rendering = False
        _raise_pending()
