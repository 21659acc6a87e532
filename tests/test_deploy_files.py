"""Deployment files stay consistent with the code: compose.yaml validates, configs load in a real router."""

from __future__ import annotations

import shutil
import subprocess
import tomllib

import pytest

from support import ROOT, free_port

SCRIPTS = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"])


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="docker-compose not installed (.ci/run installs it)")
def test_compose_file_is_valid_and_uses_real_scripts():
    result = subprocess.run(["docker-compose", "-f", str(ROOT / "compose.yaml"), "config"], capture_output=True,
                            text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stderr
    for script in ("d2s2-router", "device-sim", "imu-reader", "compass-reader", "gps-reader", "fusion", "recorder",
                   "bft", "gpx-exporter"):
        assert script in SCRIPTS
        assert script in result.stdout


def test_every_script_has_a_module_folder():
    for script in SCRIPTS:
        module = (ROOT / "simulator") if script == "device-sim" else ROOT / "services" / script.replace("-", "_")
        if script == "d2s2-router":
            module = ROOT / "services" / "router"
        assert (module / "__main__.py").exists(), script


@pytest.mark.parametrize("config", ["router-cim.json5", "router-station.json5"])
def test_router_configs_start_a_real_router(procs, config):
    proc = procs.module("services.router", "--config", str(ROOT / "config" / config),
                        "--listen", f"tcp/127.0.0.1:{free_port()}")
    line = proc.wait_line("listening on", timeout=20)
    assert "tcp/127.0.0.1" in line
