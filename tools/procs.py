"""Processes for tests and benchmarks: each in its own process group, output collected, deadlines.

``tests/`` (through ``tests/support.py``) and ``bench/`` both start the product's programs with
these; bench does not import tests.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .stack import free_port

ROOT = Path(__file__).resolve().parent.parent
PYTHON = sys.executable


def wait_for(predicate, timeout: float, interval: float = 0.05, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Proc:
    """A child process in its own process group, its output collected in the background."""

    def __init__(self, args: list[str], env: dict | None = None, cwd: Path | None = None):
        full_env = dict(os.environ)
        full_env.update(env or {})
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        self.args = args
        self.popen = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=full_env,
                                      cwd=str(cwd or ROOT), start_new_session=True)
        self.stdout_lines: list[str] = []
        self.stderr_lines: list[str] = []
        self._threads = [threading.Thread(target=self._pump, args=(self.popen.stdout, self.stdout_lines), daemon=True),
                         threading.Thread(target=self._pump, args=(self.popen.stderr, self.stderr_lines), daemon=True)]
        for thread in self._threads:
            thread.start()

    @staticmethod
    def _pump(stream, lines):
        for raw in iter(stream.readline, b""):
            lines.append(raw.decode(errors="replace").rstrip("\n"))
        stream.close()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def wait_line(self, needle: str, timeout: float = 20.0, stream: str = "stdout") -> str:
        lines = self.stdout_lines if stream == "stdout" else self.stderr_lines

        def seen():
            return next((line for line in list(lines) if needle in line), None)

        def found():
            line = seen()
            if line is None and self.popen.poll() is not None:
                # it exited: what it printed last may still be in the pipe, not yet in ``lines``
                for thread in self._threads:
                    thread.join(timeout=2)
                line = seen()
                if line is None:
                    raise AssertionError(f"{self.args[:3]} exited {self.popen.returncode} before printing "
                                         f"{needle!r}:\n" + "\n".join(self.stderr_lines[-20:]))
            return line

        return wait_for(found, timeout, what=f"{needle!r} from {self.args[:3]}")

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, sig)

    def wait(self, timeout: float = 20.0) -> int:
        try:
            code = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # a service that does not end: its threads' stacks (services print them on SIGUSR1) go into
            # the failure's output, then it is left to the fixture's cleanup
            if self.popen.poll() is None:
                os.kill(self.popen.pid, signal.SIGUSR1)
                time.sleep(1.0)
            raise AssertionError(f"{self.args[:4]} still running after {timeout} s; its stderr ends:\n"
                                 + "\n".join(self.stderr_lines[-60:])) from None
        for thread in self._threads:
            thread.join(timeout=2)
        return code

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout``; returns the exit status. The process group is
        killed in the end either way: a child the process left behind goes with it."""
        if self.popen.poll() is None:
            try:
                self.signal(signal.SIGTERM)
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        self.kill()
        return self.popen.poll()

    def kill(self) -> None:
        try:
            os.killpg(self.popen.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass

    @property
    def output(self) -> str:
        return "\n".join(self.stdout_lines + self.stderr_lines)


class Procs:
    """Every process a test starts; all killed at teardown."""

    def __init__(self):
        self.items: list[Proc] = []

    def start(self, args: list[str], env: dict | None = None, cwd: Path | None = None) -> Proc:
        proc = Proc(args, env=env, cwd=cwd)
        self.items.append(proc)
        return proc

    def module(self, module: str, *args: str, env: dict | None = None) -> Proc:
        return self.start([PYTHON, "-m", module, *args], env=env)

    def router(self, *extra: str, port: int | None = None) -> tuple[Proc, str]:
        port = port or free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
        proc = self.module("services.router", "--listen", endpoint, *extra)
        proc.wait_line("listening on", timeout=20)
        return proc, endpoint

    def close(self) -> None:
        for proc in reversed(self.items):
            proc.stop(timeout=5)
