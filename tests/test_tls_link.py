"""CIM router -> station router over mutual TLS (config/tls/), with certificates made by make-certs.sh."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from support import PYTHON, ROOT, free_port

PEER = str(ROOT / "tests" / "bus_peer.py")


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_cim_to_station_over_mutual_tls(procs, tmp_path):
    pki = tmp_path / "pki"
    subprocess.run(["bash", str(ROOT / "config" / "tls" / "make-certs.sh"), str(pki), "unit1"], check=True,
                   capture_output=True, timeout=60)

    def localise(name, **replace):
        text = (ROOT / "config" / "tls" / name).read_text().replace("config/tls/pki", str(pki))
        for old, new in replace.items():
            text = text.replace(old, new)
        path = tmp_path / name
        path.write_text(text)
        return path

    tls_port = free_port()
    station_conf = localise("router-station-tls.json5", **{"tls/0.0.0.0:7448": f"tls/127.0.0.1:{tls_port}"})
    cim_conf = localise("router-cim-tls.json5", **{"tls/station:7448": f"tls/127.0.0.1:{tls_port}",
                                                   "tcp/127.0.0.1:7447": f"tcp/127.0.0.1:{free_port()}"})
    _, station_local = procs.router("--config", str(station_conf))
    cim_local = f"tcp/127.0.0.1:{free_port()}"
    procs.module("services.router", "--config", str(cim_conf), "--listen", cim_local).wait_line("listening")
    out = tmp_path / "sub.json"
    sink = procs.start([PYTHON, PEER, "sub", "--connect", station_local, "--count", "50", "--out", str(out)])
    sink.wait_line("ready")
    procs.start([PYTHON, PEER, "pub", "--connect", cim_local, "--count", "50", "--wait-subscriber", "20"])
    sink.wait_line("done", timeout=40)
    assert json.loads(out.read_text())["seqs"] == list(range(50))
