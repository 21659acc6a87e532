"""Test support for the access-control tests: a PKI from make-certs.sh, the shipped configs made
local, and probes (tests/acl_probe.py) that try things as one identity each."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

from support import PYTHON, ROOT, Proc, Procs

PROBE = str(ROOT / "tests" / "acl_probe.py")
TLS = ROOT / "config" / "tls"
ACL = ROOT / "config" / "acl"


def make_pki(out: Path, *names: str) -> Path:
    """A CA and certificates (common name = each name, plus the station router's) with make-certs.sh."""
    subprocess.run(["bash", str(TLS / "make-certs.sh"), str(out), *names], check=True, capture_output=True,
                   timeout=60)
    return out


def localise(source: Path, out: Path, **replace: str) -> Path:
    """A shipped config with its relative paths and endpoints replaced, written to ``out``."""
    text = source.read_text()
    for old, new in replace.items():
        text = text.replace(old, new)
    out.write_text(text)
    return out


def tls_client(out: Path, pki: Path, common_name: str | None, *, ca: Path | None = None) -> Path:
    """A client config made from the shipped config/tls/client-station.json5: the certificate of
    ``common_name`` from ``pki`` (None: no certificate at all), trusting ``ca`` (default pki's CA)."""
    if common_name is None:
        ca_path = json.dumps(str(ca or pki / "ca.pem"))
        out.write_text(f"{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {ca_path} }} }} }} }}")
        return out
    return localise(TLS / "client-station.json5", out, **{
        '"config/tls/pki/ca.pem"': json.dumps(str(ca or pki / "ca.pem")),
        "config/tls/pki": str(pki), "station-services.": f"{common_name}."})


class Probes:
    """Probes started together, released together: ``ready`` -> go -> ``sent`` -> stop -> ``done``."""

    def __init__(self, procs: Procs, workdir: Path):
        self.procs = procs
        self.dir = workdir
        self.go_file, self.stop_file = workdir / "go", workdir / "stop"
        self.items: dict[str, Proc] = {}

    def start(self, name: str, endpoint: str, zenoh_config: Path | None, unit: str, plan: list[str]) -> Proc:
        """A probe as ``unit``; ``zenoh_config`` holds its identity (None: a CIM service, it has none)."""
        identity = ["--zenoh-config", str(zenoh_config)] if zenoh_config else []
        self.items[name] = self.procs.start([
            PYTHON, PROBE, "--name", name, "--unit", unit, "--connect", endpoint, *identity,
            "--go", str(self.go_file), "--stop", str(self.stop_file), "--out", str(self.dir / f"{name}.json"),
            *plan])
        return self.items[name]

    def run(self, admitted: list[str], *, settle_s: float = 1.0, timeout: float = 30.0) -> dict[str, dict]:
        """Wait for the ``admitted`` probes' sessions, let them act, and return what each saw."""
        for name in admitted:
            self.items[name].wait_line("ready", timeout=timeout)
        self.go_file.touch()
        for name in admitted:
            self.items[name].wait_line('"sent"', timeout=timeout)
        time.sleep(settle_s)  # what is still in flight arrives
        self.stop_file.touch()
        for name in admitted:
            self.items[name].wait_line("done", timeout=timeout)
        return {name: json.loads((self.dir / f"{name}.json").read_text()) for name in admitted}

    def has_session(self, name: str) -> bool | None:
        """True once the probe got a session; False while it is refused and retrying; None if it died."""
        proc = self.items[name]
        if "ready" in proc.stdout_lines:
            return True
        return False if proc.popen.poll() is None else None
