"""Start and stop the whole CIM + station stack on simulated devices, as separate processes.

Used by ``make demo`` (tools/demo.py) and by the CPU benchmark. Every process
runs in its own process group with its output in a log file; ``close()``
sends SIGTERM, waits, then SIGKILLs what is left.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

PYTHON = sys.executable
ROOT = Path(__file__).resolve().parent.parent


def _ephemeral_low() -> int:
    """Where the kernel's ephemeral ports (the local ports of outgoing connections) begin."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 49152                            # the IANA dynamic range


_PORT_BLOCK = 700                               # ports per pytest-xdist worker
_next_port: dict[str, int] = {}


def free_port() -> int:
    """A loopback port free for TCP and UDP now, for a program about to be started on it.

    Not one the kernel picks (``bind(0)``): those come from the ephemeral range, where every
    outgoing connection takes its local port too, so on a busy machine another test's
    connection could take it before the program binds it. Ports come from below that range
    instead, in a block of their own per pytest-xdist worker (``PYTEST_XDIST_WORKER``),
    handed out in turn, each checked free.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    index = int(worker[2:]) if worker[2:].isdigit() else 0
    low = 10_000
    blocks = max(1, (_ephemeral_low() - low) // _PORT_BLOCK)
    first = low + (index % blocks) * _PORT_BLOCK
    if worker not in _next_port:                # apart per process too (several runs at once)
        _next_port[worker] = os.getpid() % _PORT_BLOCK
    for _ in range(_PORT_BLOCK):
        port = first + _next_port[worker] % _PORT_BLOCK
        _next_port[worker] += 1
        try:
            with socket.socket() as tcp, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
                tcp.bind(("127.0.0.1", port))
                udp.bind(("127.0.0.1", port))
            return port
        except OSError:
            continue
    with socket.socket() as sock:               # the whole block busy: let the kernel choose
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Child:
    name: str
    popen: subprocess.Popen
    log: Path

    def alive(self) -> bool:
        return self.popen.poll() is None

    def tail(self, n: int = 5) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


@dataclass
class Stack:
    """The processes of one run, with their logs in ``workdir/logs``."""

    workdir: Path
    children: list[Child] = field(default_factory=list)
    endpoint: str = ""
    prefix: list[str] = field(default_factory=list)   # e.g. ["ip", "netns", "exec", "cim"]: another host

    def __post_init__(self):
        (self.workdir / "logs").mkdir(parents=True, exist_ok=True)

    def start(self, name: str, module: str, *args: str, bus: bool = True) -> Child:
        log = self.workdir / "logs" / f"{name}.log"
        argv = [*self.prefix, PYTHON, "-m", module, *args]
        if bus:
            argv += ["--connect", self.endpoint]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        with open(log, "wb") as out:
            popen = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env,
                                     start_new_session=True)
        child = Child(name, popen, log)
        self.children.append(child)
        return child

    def router(self, *args: str, name: str = "router") -> Child:
        """A router for this stack's services on a free loopback port (``args``: e.g. its
        --config and a --connect to another router)."""
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        child = self.start(name, "services.router", "--listen", self.endpoint, *args, bus=False)
        self.wait_log(child, "listening on", 20)
        return child

    def wait_log(self, child: Child, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if needle in child.log.read_text(errors="replace"):
                return
            if not child.alive():
                raise RuntimeError(f"{child.name} exited ({child.popen.returncode}): {child.tail()}")
            time.sleep(0.05)
        raise RuntimeError(f"{child.name} did not print {needle!r} within {timeout} s: {child.tail()}")

    def wait_file(self, path: Path, timeout: float, owner: Child) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if path.exists() and path.stat().st_size:
                try:
                    return json.loads(path.read_text())
                except json.JSONDecodeError:
                    pass
            if not owner.alive():
                raise RuntimeError(f"{owner.name} exited ({owner.popen.returncode}): {owner.tail()}")
            time.sleep(0.05)
        raise RuntimeError(f"{path} did not appear within {timeout} s")

    def stop(self, child: Child, timeout: float = 15.0) -> int | None:
        if child.alive():
            os.killpg(child.popen.pid, signal.SIGTERM)
            try:
                child.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(child.popen.pid, signal.SIGKILL)
                child.popen.wait(timeout=5)
        return child.popen.returncode

    def close(self) -> None:
        for child in reversed(self.children):
            try:
                self.stop(child)
            except ProcessLookupError:
                pass

    def cpu_seconds(self) -> dict[str, float]:
        """User + system CPU seconds of each live child so far (from /proc)."""
        tick = os.sysconf("SC_CLK_TCK")
        out = {}
        for child in self.children:
            try:
                fields = Path(f"/proc/{child.popen.pid}/stat").read_text().rsplit(")", 1)[1].split()
                out[child.name] = (int(fields[11]) + int(fields[12])) / tick
            except (OSError, IndexError):
                pass
        return out


def start_system(stack: Stack, *, scenario: str, seed: int, mcap: Path, duration_s: float | None = None,
                 bft_snapshot: Path | None = None, publish_truth: bool = True,
                 router_args: tuple[str, ...] = (), bft_endpoint: str | None = None) -> dict[str, Child]:
    """Router, device simulator on ptys, three readers, fusion (fused and ins), pass-monitor, recorder, bft.

    ``router_args``: more options of the router (a --config and a --connect to a station router);
    ``bft_endpoint``: bft connects there instead (the station's router). Returns the children by
    name; the simulator ("device-sim") ends by itself when the scenario (or ``duration_s``) is over.
    """
    from simulator.scenario import load as load_scenario

    # On a real CIM the declination is site configuration; here it is the scenario's.
    declination = f"{load_scenario(scenario).magnetic.declination_deg:g}"
    kids: dict[str, Child] = {"router": stack.router(*router_args)}
    kids["recorder"] = stack.start("recorder", "services.recorder", "-o", str(mcap), "--foxglove")
    bft_args = ["--table-period", "5"] + (["--snapshot", str(bft_snapshot)] if bft_snapshot else [])
    if bft_endpoint is None:
        kids["bft"] = stack.start("bft", "services.bft", *bft_args)
    else:
        kids["bft"] = stack.start("bft", "services.bft", *bft_args, "--unit", "station", "--connect", bft_endpoint,
                                  bus=False)
    kids["fusion"] = stack.start("fusion", "services.fusion", "--aiding", "full", "--declination-deg", declination)
    kids["fusion-ins"] = stack.start("fusion-ins", "services.fusion", "--aiding", "ins",
                                     "--declination-deg", declination)
    kids["pass-monitor"] = stack.start("pass-monitor", "services.pass_monitor")
    time.sleep(1.0)  # let subscribers declare before the first sample (the recorder must see everything)
    ports_file = stack.workdir / "ports.json"
    ports_file.unlink(missing_ok=True)
    sim_args = ["--scenario", scenario, "--seed", str(seed), "--ports-file", str(ports_file)]
    if duration_s:
        sim_args += ["--duration", str(duration_s)]
    if publish_truth:
        sim_args += ["--publish-truth"]
    kids["device-sim"] = stack.start("device-sim", "simulator", *sim_args, bus=publish_truth)
    ports = stack.wait_file(ports_file, 30, kids["device-sim"])
    kids["imu-reader"] = stack.start("imu-reader", "services.imu_reader", "--port", ports["imu"])
    kids["compass-reader"] = stack.start("compass-reader", "services.compass_reader", "--port", ports["compass"])
    kids["gps-reader"] = stack.start("gps-reader", "services.gps_reader", "--port", ports["gps"])
    return kids
