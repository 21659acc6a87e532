"""device-sim's command line as a real process: ``python -m simulator`` names itself like the script."""

from __future__ import annotations

import pytest


@pytest.mark.parametrize("args", [["--scenario", "demo"], ["--scenario", "demo", "--batch", "x", "--seed", "-1"],
                                  ["--bogus"]])
def test_python_m_simulator_errors_name_device_sim(procs, args):
    proc = procs.module("simulator", *args)
    assert proc.wait(30) == 2
    lines = [l for l in proc.stderr_lines if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("device-sim: error:"), lines
