"""``make demo``: the whole system on simulated devices, end to end, in about two minutes.

Router, device simulator on pseudo-terminals, the three readers, fusion (fused
and INS-only), recorder and a station-side bft run as separate processes. When
the simulated walk is over, the recording is exported to GPX and PNG and a
summary is printed: distance walked, GPS-only / INS-only / fused error against
the simulator's truth, and the files written.

    python -m tools.demo [--scenario demo] [--seed 1] [--out out/demo]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.evaluate import error_stats, horizontal_error_m, load
from tools.stack import PYTHON, ROOT, Stack, start_system

DEADLINE_S = 270  # the whole demo must end by itself in under 5 minutes


def _say(text: str) -> None:
    print(text, flush=True)


def run(scenario: str, seed: int, out: Path) -> int:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    mcap, gpx, png, team = out / "demo.mcap", out / "demo.gpx", out / "demo.png", out / "team.json"
    t_start = time.monotonic()
    stack = Stack(out)
    _say(f"d2s2 demo: scenario {scenario!r}, seed {seed}; logs in {out / 'logs'}")
    try:
        kids = start_system(stack, scenario=scenario, seed=seed, mcap=mcap, bft_snapshot=team)
        _say(f"  router on {stack.endpoint}; simulator streaming to ptys; "
             "imu/compass/gps readers, fusion (fused + ins), recorder and bft running")
        sim = kids["device-sim"]
        last = 0.0
        while sim.alive():
            elapsed = time.monotonic() - t_start
            if elapsed > DEADLINE_S:
                raise RuntimeError("the simulated walk did not end in time")
            for name in ("router", "imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "recorder"):
                if not kids[name].alive():
                    raise RuntimeError(f"{name} stopped: {kids[name].tail()}")
            if elapsed - last >= 15:
                last = elapsed
                _say(f"  … {elapsed:4.0f} s: {_team_line(team)}")
            time.sleep(0.5)
        if sim.popen.returncode != 0:
            raise RuntimeError(f"device-sim failed: {sim.tail()}")
        time.sleep(1.5)  # the last samples reach fusion and the recorder
        for name in ("imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "bft", "recorder"):
            code = stack.stop(kids[name])
            if code not in (0, None):
                _say(f"  warning: {name} exited with status {code}: {kids[name].tail(3)}")
    except (RuntimeError, OSError) as exc:
        _say(f"demo failed: {exc}")
        return 1
    finally:
        stack.close()

    export = subprocess.run([PYTHON, "-m", "services.gpx_exporter", str(mcap), "-o", str(gpx), "--plot", str(png)],
                            cwd=ROOT, capture_output=True, text=True, timeout=120)
    if export.returncode != 0:
        _say(f"gpx-exporter failed: {export.stderr.strip()}")
        return 1
    _summary(mcap, [mcap, gpx, png, team], time.monotonic() - t_start)
    return 0


def _team_line(team: Path) -> str:
    try:
        rows = json.loads(team.read_text())
    except (OSError, json.JSONDecodeError):
        return "waiting for the first fused position"
    parts = []
    for r in rows:
        if r["lat_deg"] is None:
            parts.append(f"{r['unit']}: no fix yet")
        else:
            parts.append(f"{r['unit']} {r['mode']} at {r['lat_deg']:.6f},{r['lon_deg']:.6f} "
                         f"±{r['sigma_h_m']:.1f} m, walked {r['dist_m']:.0f} m")
    return "; ".join(parts) or "waiting for the first fused position"


def _fmt(value: float | None, unit: str = " m") -> str:
    return f"{value:7.1f}{unit}" if value is not None else "      -  "


def _size(n: int) -> str:
    return f"{n} B" if n < 1024 else f"{n / 1024:.0f} kB" if n < 1024 ** 2 else f"{n / 1024 ** 2:.1f} MB"


def _summary(mcap: Path, files: list[Path], elapsed_s: float) -> None:
    tracks = load(mcap)
    truth = tracks.truth
    walked = float(truth[-1, 4] - truth[0, 4]) if len(truth) else float("nan")
    _say("")
    _say(f"Distance walked (truth): {walked:.0f} m in {(truth[-1, 0] - truth[0, 0]) / 1e9:.0f} s")
    _say(f"{'track':8s} {'points':>7s} {'RMS':>9s} {'max':>9s} {'end':>9s}   horizontal error against the truth")
    for name, track in (("gps", tracks.gps), ("ins", tracks.nav["ins"]), ("fused", tracks.nav["fused"])):
        s = error_stats(track, truth)
        _say(f"{name:8s} {s['n']:7d} {_fmt(s['rms_m'])} {_fmt(s['max_m'])} {_fmt(s['end_m'])}")
    fused = tracks.nav["fused"]
    if len(fused) and len(truth):
        outdoors = truth[truth[:, 5] > 0]
        if len(outdoors) and outdoors[-1, 0] < truth[-1, 0]:
            t_in = outdoors[-1, 0]
            indoor_walk = float(truth[-1, 4] - outdoors[-1, 4])
            err = horizontal_error_m(fused[fused[:, 0] > t_in], truth)
            if len(err):
                pct = 100 * err[-1] / indoor_walk if indoor_walk > 0 else float("nan")
                _say(f"Indoors without GPS: walked {indoor_walk:.0f} m; fused error at the end {err[-1]:.1f} m "
                     f"({pct:.1f} % of the distance), max {err.max():.1f} m")
        dr = sum(1 for m in tracks.modes["fused"] if m == "dead_reckoning")
        _say(f"Fused modes: {dr} of {len(tracks.modes['fused'])} nav messages in dead reckoning")
    _say(f"Station view at the end (bft): {_team_line(files[3])}")
    _say("")
    _say("Files written:")
    for path in files:
        if path.exists():
            _say(f"  {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}  ({_size(path.stat().st_size)})")
    _say(f"Demo finished in {elapsed_s:.0f} s. Open {files[2]} to see the tracks; {files[0].name} opens in Foxglove.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="demo")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "demo")
    args = parser.parse_args(argv)
    return run(args.scenario, args.seed, args.out.resolve())


if __name__ == "__main__":
    sys.exit(main())
