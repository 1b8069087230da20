"""Ctrl-C in the headless commands. A KeyboardInterrupt raised inside one of Cycles' Python callbacks during a
render is swallowed by Blender (the run then goes on, or fails later with a confusing error), so SIGINT is
recorded by a handler of our own: outside a render it raises KeyboardInterrupt at once, as Python's default
does; during a render it is only recorded, and raised as KeyboardInterrupt as soon as the render returns."""

import contextlib
import signal
from collections.abc import Iterator


class _State:
    installed = False
    rendering = False
    pending = False


def _record(signum, frame) -> None:
    if _State.rendering:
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


@contextlib.contextmanager
def during_render() -> Iterator[None]:
    """Around one render: a SIGINT inside is recorded and raised as KeyboardInterrupt once the render is over
    (whatever the render itself ended with). Without sigint_recorded (the UI) it changes nothing."""
    if not _State.installed:
        yield
        return
    _State.rendering = True
    try:
        yield
    finally:
        _State.rendering = False
        if _State.pending:
            _State.pending = False
            raise KeyboardInterrupt
