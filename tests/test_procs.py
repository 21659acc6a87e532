"""The process helper the tests and benchmarks start programs with (tools/procs.py)."""

from __future__ import annotations

import time

import pytest

from support import PYTHON
from tools.procs import Proc


def test_a_line_printed_just_before_exiting_is_seen(monkeypatch):
    """A program that prints its last line and exits at once: the line may still be in the pipe
    when the exit is noticed. wait_line must read the rest before it calls the line missing
    (an access-control run on a loaded machine failed on a probe's "done" this way)."""
    pump = Proc._pump

    def slow_pump(stream, lines):
        time.sleep(0.5)                 # the reader is late, as a busy machine makes it
        pump(stream, lines)

    monkeypatch.setattr(Proc, "_pump", staticmethod(slow_pump))
    proc = Proc([PYTHON, "-c", "print('done', flush=True)"])
    proc.popen.wait(timeout=20)         # exited before the reader has read anything
    assert proc.wait_line("done", timeout=5) == "done"


def test_a_line_never_printed_is_reported_with_the_exit_status():
    proc = Proc([PYTHON, "-c", "import sys; print('other'); sys.exit(3)"])
    with pytest.raises(AssertionError, match="exited 3 before printing 'done'"):
        proc.wait_line("done", timeout=10)
