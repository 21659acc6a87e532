"""``make demo``: the whole system on simulated devices, end to end, in about two minutes.

Two routers, as on the CIM and at the station, linked by a "radio" (a relay
on a unix socket that counts what crosses it; the CIM router's radio rules
apply to that link only). On the CIM side: device simulator on
pseudo-terminals, the three readers, fusion (fused and INS-only), the
man-down alarm (pass-monitor) and the recorder; on the station side: bft and a recorder of the team. When the
simulated walk is over, what follows a mission: the CIM's recording smoothed
(``fusion smooth``), exported to GPX and PNG, and the mission report; and a
summary is printed: distance walked, GPS-only / INS-only / fused / smoothed error against
the simulator's truth, the bytes per second that crossed the radio, what the
station recorded, and the files written.

    python -m tools.demo [--scenario demo] [--seed 1] [--duration S] [--out out/demo]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.evaluate import error_stats, horizontal_error_m, load
from tools.radio import Relay, radio_config, socket_endpoint, station_config
from tools.stack import PYTHON, ROOT, Stack, start_system

DEADLINE_S = 270  # the whole demo must end by itself in under 5 minutes


def _say(text: str) -> None:
    print(text, flush=True)


def run(scenario: str, seed: int, out: Path, duration_s: float | None = None) -> int:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    mcap, gpx, png, team = out / "demo.mcap", out / "demo.gpx", out / "demo.png", out / "team.json"
    station_mcap = out / "station.mcap"
    t_start = time.monotonic()
    stack = Stack(out)
    station = Stack(out / "station")
    sockets = Path(tempfile.mkdtemp(prefix="d2s2-demo-"))      # unix socket paths must be short
    relay = None
    _say(f"d2s2 demo: scenario {scenario!r}, seed {seed}; logs in {out / 'logs'}")
    try:
        station.router("--config", str(station_config(out / "router-station.json5")),
                       "--listen", socket_endpoint(sockets / "station.sock"), name="station-router")
        relay = Relay(sockets / "radio.sock", sockets / "station.sock")
        station.start("recorder-station", "services.recorder", "-o", str(station_mcap), "--unit", "station")
        kids = start_system(stack, scenario=scenario, seed=seed, mcap=mcap, bft_snapshot=team, duration_s=duration_s,
                            router_args=("--config", str(radio_config(out / "router-cim.json5")),
                                         "--connect", relay.endpoint),
                            bft_endpoint=station.endpoint)
        _say(f"  CIM router on {stack.endpoint}, linked by the radio relay to the station router on "
             f"{station.endpoint}; simulator streaming to ptys; on the CIM: imu/compass/gps readers, fusion "
             "(fused + ins), pass-monitor, recorder; at the station: bft and a recorder")
        radio_t0, radio_b0 = None, (0, 0)
        sim = kids["device-sim"]
        last = 0.0
        while sim.alive():
            elapsed = time.monotonic() - t_start
            if elapsed > DEADLINE_S:
                raise RuntimeError("the simulated walk did not end in time")
            for name in ("router", "imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "pass-monitor",
                         "recorder"):
                if not kids[name].alive():
                    raise RuntimeError(f"{name} stopped: {kids[name].tail()}")
            if radio_t0 is None and elapsed > 20:         # steady state: everything started and aligned
                radio_t0, radio_b0 = time.monotonic(), relay.counts()
            if elapsed - last >= 15:
                last = elapsed
                _say(f"  … {elapsed:4.0f} s: {_team_line(team)}")
            time.sleep(0.5)
        radio = None
        if radio_t0 is not None:
            up, down = relay.counts()
            span = time.monotonic() - radio_t0
            radio = ((up - radio_b0[0]) / span, (down - radio_b0[1]) / span, span)
        if sim.popen.returncode != 0:
            raise RuntimeError(f"device-sim failed: {sim.tail()}")
        time.sleep(1.5)  # the last samples reach fusion and the recorder
        for name in ("imu-reader", "compass-reader", "gps-reader", "fusion", "fusion-ins", "pass-monitor", "bft",
                     "recorder"):
            code = stack.stop(kids[name])
            if code not in (0, None):
                _say(f"  warning: {name} exited with status {code}: {kids[name].tail(3)}")
        for child in station.children:
            if child.name == "recorder-station":
                station.stop(child)
    except (RuntimeError, OSError) as exc:
        _say(f"demo failed: {exc}")
        return 1
    finally:
        stack.close()
        station.close()
        if relay is not None:
            relay.close()
        shutil.rmtree(sockets, ignore_errors=True)

    # after the mission, as the README says: the smoothed track, the GPX and its picture, the report
    smoothed, report = out / "smoothed.mcap", out / "report.html"
    for what, command in (
            ("fusion smooth", ["services.fusion", "smooth", str(mcap), "-o", str(smoothed)]),
            ("gpx-exporter", ["services.gpx_exporter", str(mcap), str(smoothed), "-o", str(gpx), "--plot", str(png)]),
            ("the mission report", ["services.gpx_exporter", str(mcap), str(smoothed), "--report", str(report)])):
        done = subprocess.run([PYTHON, "-m", *command], cwd=ROOT, capture_output=True, text=True, timeout=180)
        if done.returncode != 0:
            _say(f"{what} failed: {done.stderr.strip()}")
            return 1
    _summary(mcap, [mcap, gpx, png, team, station_mcap, smoothed, report], time.monotonic() - t_start, radio)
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


def _summary(mcap: Path, files: list[Path], elapsed_s: float, radio=None) -> None:
    tracks = load(mcap)
    truth = tracks.truth
    walked = float(truth[-1, 4] - truth[0, 4]) if len(truth) else float("nan")
    _say("")
    _say(f"Distance walked (truth): {walked:.0f} m in {(truth[-1, 0] - truth[0, 0]) / 1e9:.0f} s")
    _say(f"{'track':8s} {'points':>7s} {'RMS':>9s} {'max':>9s} {'end':>9s}   horizontal error against the truth")
    after = load(files[5]).nav.get("smoothed") if files[5].exists() else None
    for name, track in (("gps", tracks.gps), ("ins", tracks.nav["ins"]), ("fused", tracks.nav["fused"]),
                        ("smoothed", after)):
        if track is None:
            continue
        s = error_stats(track, truth)
        _say(f"{name:8s} {s['n']:7d} {_fmt(s['rms_m'])} {_fmt(s['max_m'])} {_fmt(s['end_m'])}"
             + ("   (after the mission: fusion smooth)" if name == "smoothed" else ""))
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
    if radio is not None:
        up, down, span = radio
        _say(f"Radio between the CIM and station routers, steady state over {span:.0f} s: {up:.0f} B/s CIM -> "
             f"station, {down:.0f} B/s back (budget 1 kB/s per unit)")
    if files[4].exists():
        at_station = load(files[4])
        _say(f"Station recording: {len(at_station.nav['fused'])} nav/fused (1 Hz over the radio; the CIM recorded "
             f"{len(tracks.nav['fused'])}), no sensor stream")
    _say("")
    _say("Files written:")
    for path in files:
        if path.exists():
            _say(f"  {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}  ({_size(path.stat().st_size)})")
    _say(f"Demo finished in {elapsed_s:.0f} s. Open {files[2]} to see the tracks and {files[6]} for the mission "
         f"report; {files[0].name} opens in Foxglove.")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="demo", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="demo")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--duration", type=float, metavar="S",
                        help="simulate only the first S seconds of the scenario (default: all of it)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "demo")
    args = parser.parse_args(argv)
    if args.duration is not None and not 10.0 <= args.duration <= 3600.0:
        parser.error("--duration must be 10-3600 s")
    return run(args.scenario, args.seed, args.out.resolve(), args.duration)


if __name__ == "__main__":
    sys.exit(main())
