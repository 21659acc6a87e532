"""Real-time mode: the three devices' bytes on pseudo-terminals, paced by the scenario clock.

Each device gets a pty pair. The slave (``/dev/pts/N``) is what a reader
opens with pyserial; the simulator keeps its own handle on every slave so a
reader that opens and closes the port never makes the master side fail with
EIO. The master is non-blocking: when nobody reads a port, the kernel's
buffer fills and further bytes are dropped and counted, as a serial line
without a listener loses them; the simulator itself never blocks.

Time: the scenario starts on a whole second of the host clock (so GPS fixes
fall on whole UTC seconds, as a receiver's do); ``t_ns`` of everything the
simulator implies is ``start_ns + t_s * 1e9`` on that clock. Each frame is
written when its last byte would arrive at the host (``t_rx_s``), measured on
the monotonic clock.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import struct
import termios
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .devices import Simulation, simulate, simulate_gps
from .scenario import Scenario

DEVICES = ("imu", "compass", "gps")
STALE_S = 1.5          # unread backlog (seconds of the device's bytes) that means nobody is reading
TTY_BUFFER_BYTES = 4095  # what the kernel's tty line buffer (FIONREAD) can show at most


@dataclass
class Pty:
    device: str
    master: int
    slave: int
    path: str
    baud: int
    written: int = 0
    dropped: int = 0
    overflowed: bool = False
    stale_bytes: int = 3000

    def write(self, data: bytes) -> None:
        try:
            n = os.write(self.master, data)
        except BlockingIOError:
            n = 0
        except OSError:  # EIO and friends: the line is gone for this frame
            n = 0
        self.written += n
        if n < len(data):
            self.dropped += len(data) - n
            self.overflowed = True

    def drain_input(self) -> None:
        """Discard what a reader may have written to the device (never let it fill up)."""
        try:
            while os.read(self.master, 4096):
                pass
        except (BlockingIOError, OSError):
            pass

    def discard_stale(self) -> None:
        """Empty the line when nobody reads it, so a reader that opens later gets fresh bytes.

        A serial port that no process reads loses what arrives; a pty keeps
        tens of kilobytes (seconds of IMU frames). When the master overflowed
        since the last call, or more than about 1.5 s of the device's bytes
        wait unread (a reader that reads keeps a few frames at most), the
        simulator reads the slave empty itself; those bytes count as dropped.
        """
        try:
            waiting = struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]
        except OSError:
            return
        if self.overflowed or waiting > self.stale_bytes:
            try:
                while True:
                    chunk = os.read(self.slave, 65536)
                    if not chunk:
                        break
                    self.dropped += len(chunk)
            except (BlockingIOError, OSError):
                pass
        self.overflowed = False

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpLine:
    """A device served on a TCP port, as a ser2net serial server serves a real one: the reader opens
    ``socket://HOST:PORT``. One client at a time (a new connection replaces the old one); bytes
    written while no client is connected, or that the client's socket cannot take now, are dropped
    and counted, as on a serial line nobody reads."""

    def __init__(self, device: str, host: str, port: int, baud: int):
        import socket

        self.device, self.baud = device, baud
        self.written = self.dropped = 0
        self.stale_bytes = 0
        self._server = socket.create_server((host, port), reuse_port=False)
        self._server.setblocking(False)
        self.port = self._server.getsockname()[1]
        self.path = f"socket://{host if host not in ('', '0.0.0.0') else '127.0.0.1'}:{self.port}"
        self._client = None

    def _accept(self) -> None:
        try:
            conn, _ = self._server.accept()
        except (BlockingIOError, OSError):
            return
        conn.setblocking(False)
        if self._client is not None:
            self._client.close()
        self._client = conn

    def write(self, data: bytes) -> None:
        self._accept()
        n = 0
        if self._client is not None:
            try:
                n = self._client.send(data)
            except BlockingIOError:
                n = 0
            except OSError:          # the reader went away
                self._client.close()
                self._client = None
        self.written += n
        self.dropped += len(data) - n

    def drain_input(self) -> None:
        if self._client is None:
            return
        try:
            while True:
                chunk = self._client.recv(4096)
                if not chunk:                    # closed by the reader
                    self._client.close()
                    self._client = None
                    return
        except (BlockingIOError, OSError):
            pass

    def discard_stale(self) -> None:
        """Nothing waits on a socket that nobody reads: the kernel refuses it and write() counts it."""

    def close(self) -> None:
        for sock in (self._client, self._server):
            if sock is not None:
                try:
                    sock.close()
                except OSError:
                    pass


_BAUD = {4800: termios.B4800, 9600: termios.B9600, 19200: termios.B19200, 38400: termios.B38400,
         57600: termios.B57600, 115200: termios.B115200, 230400: getattr(termios, "B230400", termios.B115200)}


def open_pty(device: str, baud: int) -> Pty:
    master, slave = os.openpty()
    tty.setraw(slave)
    attrs = termios.tcgetattr(slave)
    speed = _BAUD.get(baud, termios.B115200)
    attrs[4] = attrs[5] = speed
    termios.tcsetattr(slave, termios.TCSANOW, attrs)
    os.set_blocking(master, False)
    os.set_blocking(slave, False)  # only our handle: discard_stale must never wait
    return Pty(device, master, slave, os.ttyname(slave), baud)


def write_ports_file(path: Path, ptys: dict[str, Pty]) -> None:
    """Write ``{"imu": "/dev/pts/N", ...}`` atomically (rename of a complete file)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({d: p.path for d, p in ptys.items()}) + "\n")
    os.replace(tmp, path)


@dataclass
class Schedule:
    """Every write of a run, in time order: ``t_s[i]`` device ``dev[i]`` payload ``data[i]``."""

    t_s: np.ndarray
    dev: np.ndarray
    data: list
    truth_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))


def schedule(sim: Simulation, truth_hz: float | None = None) -> Schedule:
    """The writes of a simulation (and the truth instants, when truth is published)."""
    times, devs, data = [], [], []
    imu = sim.imu
    idx = np.flatnonzero(imu.sent)
    times.append(imu.t_rx_s[idx])
    devs.append(np.zeros(idx.size, np.int8))
    data.extend(imu.frames())
    times.append(sim.compass.t_rx_s)
    devs.append(np.ones(sim.compass.t_s.size, np.int8))
    data.extend(sim.compass.sentences)
    for ep in sim.gps:
        times.append(np.asarray(ep.t_rx_s))
        devs.append(np.full(len(ep.sentences), 2, np.int8))
        data.extend(ep.sentences)
    t = np.concatenate(times)
    d = np.concatenate(devs)
    order = np.argsort(t, kind="stable")
    truth_t = np.arange(0.0, sim.duration_s + 1e-9, 1.0 / truth_hz) if truth_hz else np.zeros(0)
    return Schedule(t[order], d[order], [data[i] for i in order.tolist()], truth_t)


def start_on_whole_second(lead_s: float, now_ns: int | None = None) -> int:
    now = time.time_ns() if now_ns is None else now_ns
    return ((now + int(lead_s * 1e9)) // 1_000_000_000 + 1) * 1_000_000_000


def run(sc: Scenario, seed: int, ports_file: Path | None, *, duration_s: float | None, stop: threading.Event,
        truth_publisher=None, log=print, lead_s: float = 1.5,
        serve: tuple[str, int] | None = None) -> dict[str, dict[str, int]]:
    """Open the ptys (or, with ``serve`` = (host, first port), TCP ports: imu, compass, gps on three
    consecutive ports), write the ports file, stream until the end (or ``stop``); returns byte counters."""
    ptys: dict = {}
    try:
        baud = {"imu": sc.imu.baud, "compass": sc.compass.baud, "gps": sc.gps.baud}
        for k, dev in enumerate(DEVICES):
            if serve is None:
                ptys[dev] = open_pty(dev, baud[dev])
            else:
                host, first = serve
                ptys[dev] = TcpLine(dev, host, first + k if first else 0, baud[dev])
        if ports_file is not None:
            write_ports_file(ports_file, ptys)
        for dev, p in ptys.items():
            log(f"device-sim: {dev} on {p.path} ({p.baud} baud)")
        start_ns = start_on_whole_second(lead_s)
        sim = simulate(dataclasses.replace(sc, start_ns=start_ns), seed, duration_s)
        if time.time_ns() > start_ns - 300_000_000:
            # a slow machine took longer than the lead: start on a later second; only the GPS
            # sentences carry the absolute time (whole-second starts give the same epochs)
            start_ns = start_on_whole_second(0.5)
            sc2 = dataclasses.replace(sc, start_ns=start_ns)
            sim.scenario = sc2
            sim.gps, sim.blunders = simulate_gps(sc2, sim.trajectory, seed, sim.duration_s)
        sc = sim.scenario
        plan = schedule(sim, 10.0 if truth_publisher is not None else None)
        st = sim.trajectory.state(plan.truth_t_s) if plan.truth_t_s.size else None
        mono0 = time.monotonic() + (start_ns - time.time_ns()) / 1e9
        log(f"device-sim: streaming {sc.name} seed {seed}, {sim.duration_s:g} s from t_ns {start_ns}")
        order = [ptys[d] for d in DEVICES]
        span = max(sim.duration_s, 1.0)
        for k, p in enumerate(order):
            per_s = sum(len(plan.data[m]) for m in np.flatnonzero(plan.dev == k).tolist()) / span
            p.stale_bytes = int(min(TTY_BUFFER_BYTES * 0.8, max(256.0, STALE_S * per_s)))
        i, j, n, nt = 0, 0, len(plan.data), plan.truth_t_s.size
        last_drain = 0.0
        while (i < n or j < nt) and not stop.is_set():
            t_next = min(plan.t_s[i] if i < n else np.inf, plan.truth_t_s[j] if j < nt else np.inf)
            delay = mono0 + t_next - time.monotonic()
            if delay > 0:
                if stop.wait(delay):
                    break
            now_s = time.monotonic() - mono0
            while i < n and plan.t_s[i] <= now_s:
                order[plan.dev[i]].write(plan.data[i])
                i += 1
            while j < nt and plan.truth_t_s[j] <= now_s:
                _publish_truth(truth_publisher, sim, st, j)
                j += 1
            if now_s - last_drain > 1.0:
                last_drain = now_s
                for p in order:
                    p.drain_input()
                    p.discard_stale()
        if not stop.is_set():
            # let the last frames leave before the ports close
            stop.wait(0.2)
        return {d: {"written": p.written, "dropped": p.dropped} for d, p in ptys.items()}
    finally:
        for p in ptys.values():
            p.close()


def _publish_truth(pub, sim: Simulation, st, j: int) -> None:
    sc = sim.scenario
    t = float(st.t_s[j])
    blunder = any(b.start_s <= t < b.end_s for b in sim.blunders)
    disturbed = any(w.start_s <= t < w.end_s for w in sc.magnetic.disturbances)
    pub.put(t_ns=sc.start_ns + int(round(t * 1e9)), lat_deg=float(st.lat_deg[j]), lon_deg=float(st.lon_deg[j]),
            h_m=float(st.h_m[j]), vel_ned_mps=st.v_n[j].tolist(), roll_deg=float(np.degrees(st.roll_rad[j])),
            pitch_deg=float(np.degrees(st.pitch_rad[j])), yaw_deg=float(st.yaw_deg[j]), dist_m=float(st.dist_m[j]),
            gps=sc.gps_condition(t), blunder=blunder, mag_disturbed=disturbed)
