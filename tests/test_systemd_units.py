"""deploy/systemd: the unit files pass systemd's own check, and the CIM's and the station's units,
started with the commands and the environment systemd would give them, make a working CIM and station
(on simulated devices, a free port each, in a folder of the test's)."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bus_schema import codec, keys
from bus_schema.mcap import iter_records
from bus_schema.messages import Health
from support import PYTHON, ROOT, free_port, wait_for

pytestmark = pytest.mark.timeout(240)

UNITS = ROOT / "deploy" / "systemd"
INSTALLED = "/opt/d2s2-nav"
CIM = ["d2s2-router", "d2s2-imu-reader", "d2s2-compass-reader", "d2s2-gps-reader", "d2s2-fusion",
       "d2s2-fusion-ins", "d2s2-pass-monitor", "d2s2-recorder"]
STATION = ["d2s2-station-router", "d2s2-bft", "d2s2-station-recorder", "d2s2-gpx-exporter"]


def _service(name: str) -> dict[str, str]:
    """The [Service] section of a unit (each key once in these files)."""
    section, out = None, {}
    for line in (UNITS / f"{name}.service").read_text().splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line and not line.startswith("#"):
            key, value = line.split("=", 1)
            out[key] = value
    return out


def _env_file(overrides: dict[str, str]) -> dict[str, str]:
    env = {}
    for line in (UNITS / "d2s2.env.example").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            key, value = line.split("=", 1)
            env[key] = value
    env.update(overrides)
    return env


def _command(name: str, env: dict[str, str]) -> list[str]:
    """ExecStart as systemd runs it: ${VAR} from the environment file, the programs of this checkout's venv."""
    exec_start = _service(name)["ExecStart"]
    words = [re.sub(r"\$\{(\w+)\}", lambda m: env[m.group(1)], word) for word in exec_start.split()]
    assert words[0].startswith(f"{INSTALLED}/.venv/bin/"), words[0]
    return [str(Path(sys.executable).parent / Path(words[0]).name), *words[1:]]


def test_every_unit_passes_systemd_analyze_verify(tmp_path):
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("no systemd-analyze: `make test` installs Debian's systemd as root")
    env_file = tmp_path / "d2s2.env"
    shutil.copy(UNITS / "d2s2.env.example", env_file)
    files = []
    for unit in sorted(UNITS.glob("d2s2-*.*")):
        text = unit.read_text().replace(f"{INSTALLED}/.venv/bin", str(Path(sys.executable).parent))
        text = text.replace(INSTALLED, str(ROOT)).replace("/etc/d2s2/d2s2.env", str(env_file))
        files.append(tmp_path / unit.name)
        files[-1].write_text(text)
    assert {f.stem for f in files} == set(CIM + STATION) | {"d2s2-cim", "d2s2-station"}
    proc = subprocess.run([analyze, "verify", "--man=no", *map(str, files)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and not proc.stderr.strip(), proc.stderr


def test_the_targets_want_every_unit_of_their_side():
    for target, names in (("d2s2-cim", CIM), ("d2s2-station", STATION)):
        wants = set()
        for line in (UNITS / f"{target}.target").read_text().splitlines():
            if line.startswith("Wants="):
                wants.update(line.split("=", 1)[1].split())
        assert wants == {f"{n}.service" for n in names}, target
        for name in names:
            service = (UNITS / f"{name}.service").read_text()
            assert f"PartOf={target}.target" in service and f"WantedBy={target}.target" in service, name


def _health_of(endpoint: str, unit: str, wanted: set[str], timeout: float) -> dict[str, Health]:
    """Health of each wanted service of ``unit``, once every one has spoken."""
    from services.common.bus import BusConfig, open_session

    seen: dict[str, Health] = {}
    lock = threading.Lock()

    def on(sample):
        msg = codec.decode(Health, sample.payload.to_bytes())
        with lock:
            seen[msg.service] = msg

    with open_session(BusConfig(connect=(endpoint,))) as session:
        sub = session.declare_subscriber(f"d2s2/{unit}/health/**", on)
        wait_for(lambda: wanted <= set(seen), timeout, what=f"health of {sorted(wanted - set(seen))}")
        sub.undeclare()
    return dict(seen)


def test_the_cim_and_station_units_run_as_systemd_would_start_them(procs, tmp_path):
    station_port, cim_port, web_port = free_port(), free_port(), free_port()
    configs = {}
    for name, source, port in (("cim", "router-cim.json5", cim_port), ("station", "router-station.json5", station_port)):
        text = (ROOT / "config" / source).read_text()
        text, n = re.subn(r"listen: \{ endpoints: \[[^\]]*\] \}", f'listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }}',
                          text)
        assert n == 1
        configs[name] = tmp_path / source
        configs[name].write_text(text)
    ports_file = tmp_path / "ports.json"
    procs.module("simulator", "--scenario", "demo", "--ports-file", str(ports_file), "--duration", "60")
    wait_for(ports_file.exists, 20, what="the simulated devices")
    ports = json.loads(ports_file.read_text())
    data = {"cim": tmp_path / "cim-data", "station": tmp_path / "station-data"}
    for folder in data.values():
        folder.mkdir()
    sides = {
        "cim": (CIM, _env_file({"D2S2_UNIT": "alpha", "D2S2_CONNECT": f"tcp/127.0.0.1:{cim_port}",
                                "D2S2_STATION": f"tcp/127.0.0.1:{station_port}",
                                "D2S2_ROUTER_CONFIG": str(configs["cim"]), "D2S2_IMU_PORT": ports["imu"],
                                "D2S2_COMPASS_PORT": ports["compass"], "D2S2_GPS_PORT": ports["gps"],
                                "D2S2_DECLINATION_DEG": "2.1", "D2S2_DATA": str(data["cim"])})),
        "station": (STATION, _env_file({"D2S2_UNIT": "station", "D2S2_CONNECT": f"tcp/127.0.0.1:{station_port}",
                                        "D2S2_ROUTER_CONFIG": str(configs["station"]),
                                        "D2S2_WEB": f"127.0.0.1:{web_port}", "D2S2_DATA": str(data["station"])})),
    }
    started = {}
    for side, (names, env) in sides.items():
        for name in names:
            # what systemd gives the process: the environment file, the working directory
            started[name] = procs.start(_command(name, env), env=env, cwd=Path(_service(name)["WorkingDirectory"]
                                                                               .replace(INSTALLED, str(ROOT))))
    cim_health = _health_of(f"tcp/127.0.0.1:{cim_port}", "alpha", {"imu-reader", "compass-reader", "gps-reader", "fusion",
                                                          "fusion-ins", "pass-monitor", "recorder"}, 90)
    assert all(h.status != "error" for h in cim_health.values()), cim_health
    wait_for(lambda: _health_of(f"tcp/127.0.0.1:{cim_port}", "alpha", {"fusion"}, 30)["fusion"].status == "ok", 60,
             what="fusion to navigate")
    # at the station: its own services, and the CIM's nav across the link
    station_health = _health_of(f"tcp/127.0.0.1:{station_port}", "station", {"bft", "recorder", "gpx-exporter"}, 60)
    assert all(h.status != "error" for h in station_health.values()), station_health
    wait_for(lambda: (data["station"] / "team.gpx").exists(), 60, what="the live GPX")
    for name in reversed(CIM + STATION):          # systemctl stop: SIGTERM, and each ends cleanly
        assert started[name].stop() == 0, (name, started[name].output[-2000:])
    recorded = {r.topic for path in data["cim"].glob("cim-*.mcap") for r in iter_records(path)}
    assert keys.nav("d2s2", "alpha", "fused") in recorded and keys.sensor("d2s2", "alpha", "imu") in recorded
    at_station = {r.topic for path in data["station"].glob("station-*.mcap") for r in iter_records(path)}
    assert keys.nav("d2s2", "alpha", "fused") in at_station
