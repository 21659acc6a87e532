"""Test support: free loopback ports, processes in their own groups with deadlines, a real router."""

from __future__ import annotations

from pathlib import Path

from tools.procs import PYTHON, Proc, Procs, wait_for  # noqa: F401  (shared with bench)
from tools.stack import free_port  # noqa: F401  (one free-port helper for tests and tools)

#: where a test that expects a program to stop before it connects points it: nobody listens on
#: port 1, so a program that wrongly went on would wait there, not on someone's live router
NO_ROUTER = "tcp/127.0.0.1:1"

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"


def wait_subscribed(session, key_exprs, timeout: float, what: str) -> None:
    """Until a subscriber of another process matches each key (probe publishers on ``session``,
    undeclared after): the process is listening before the test starts what it must hear."""
    probes = [session.declare_publisher(k) for k in key_exprs]
    try:
        wait_for(lambda: all(p.matching_status.matching for p in probes), timeout, what=what)
    finally:
        for probe in probes:
            probe.undeclare()


def team_recording(path: Path, units, *, first_seed: int, duration_s: float, scenario: str = "demo") -> Path:
    """One recording of several simulated units (each its own seed), as a station would hold."""
    from bus_schema.mcap import BusMcapWriter, iter_records
    from simulator.batch import write_batch

    parts = [write_batch(scenario, first_seed + i, path.parent / f"{path.stem}-{unit}", duration_s=duration_s,
                         unit=unit) for i, unit in enumerate(units)]
    with BusMcapWriter(path) as writer:
        for part in parts:
            for rec in iter_records(part):
                writer.write_bytes(rec.topic, rec.data, log_time_ns=rec.log_time_ns,
                                   publish_time_ns=rec.publish_time_ns, sequence=rec.sequence,
                                   type_name=rec.type_name)
    return path


def headless_chromium(width: int = 1200, height: int = 2000):
    """A headless Chromium through selenium, or a pytest skip where Debian's chromium and
    chromium-driver are absent (`make test` installs them as root)."""
    import shutil

    import pytest

    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if not (chromium and driver):
        pytest.skip("no chromium/chromedriver: `make test` installs Debian's chromium and chromium-driver as root")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}"):
        opts.add_argument(arg)
    browser = webdriver.Chrome(service=Service(driver), options=opts)
    browser.set_page_load_timeout(15)
    browser.set_script_timeout(10)
    return browser
