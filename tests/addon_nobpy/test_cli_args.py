"""cnos-onboard's argument parsing and Ctrl-C handling, which run before (and around) any bpy import."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from blender_addon.core.interrupts import during_render, sigint_recorded

REPO = Path(__file__).resolve().parents[2]


def test_cli_rejects_a_view_count_that_is_not_an_icosphere(tmp_path):
    result = subprocess.run([sys.executable, "-m", "blender_addon.cli", str(tmp_path / "m.ply"), "--out",
                             str(tmp_path / "pack"), "--views", "40"], cwd=REPO, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "invalid choice: 40" in result.stderr


def test_sigint_during_a_render_is_raised_once_the_render_returns(default_sigint):
    with sigint_recorded():
        finished = False
        with pytest.raises(KeyboardInterrupt), during_render():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler runs here and only records it
            finished = True
        assert finished
        with pytest.raises(KeyboardInterrupt):  # outside a render: at once, as Python's default
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_an_ignored_sigint_stays_ignored(default_sigint):
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a nohup or background job
    with sigint_recorded(), during_render():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
