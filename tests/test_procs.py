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


def test_free_ports_are_outside_the_kernels_ephemeral_range_and_apart_per_worker(monkeypatch):
    """A port from the ephemeral range can be taken by any outgoing connection before the
    program it was handed to binds it (a loaded run failed to start a router that way)."""
    from tools import stack

    low = stack._ephemeral_low()
    monkeypatch.setattr(stack, "_next_port", {})
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw0")
    first = [stack.free_port() for _ in range(5)]
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw1")
    second = [stack.free_port() for _ in range(5)]
    assert len(set(first + second)) == 10 and all(10_000 <= p < low for p in first + second)
    assert max(first) < min(second)                  # one block per worker
