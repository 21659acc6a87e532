"""IMU gaps and clock steps: what losing IMU samples, or a step of the CIM's clock, costs the track.

A reader restarted by systemd, a cable pulled, a CIM whose clock is set ahead once it reaches a
time source: none is in the accuracy scenarios, all happen on a deployed unit. Three tables:

- **campaign walks** (:mod:`.campaign` variants of test3, indoors from a known start, and test4,
  whose last 120 s are without GNSS), IMU samples removed at two places in each walk (test3: at
  30 % and 60 % of it; test4: at 80 % and 90 %, inside the outage), the frame counter moving on
  past them as a device's does: how much the error at the end of the walk grows (the same walk
  without the gap less), mean / p90 / max, and the lowest share of outputs after the gap whose
  error is inside 2 sigma;
- **the real walk** (:mod:`.realwalk`, RTK input), IMU samples removed inside a GNSS outage: the
  error at the end of the window that holds the gap;
- **clock steps**: a simulated walk whose clock steps 40 s in (the compass at once, the IMU 0.3 s
  later, the GPS 1.5 s later), the track after the step against the same walk without it.

Tuning seeds (``--seeds tune``: 1000+) and reporting seeds (``--seeds report``: 2000+, the
default) as in the campaign.

    python -m bench.gaps [--walks 6] [--seeds report|tune] [--jobs N] [--quick] [--set NAME=VALUE]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from .campaign import SEED_BASE, write_variant
from .realwalk import OUT

GAPS_S = (1.0, 3.0, 6.0, 10.0)
PLACES = {"test3": (0.3, 0.6), "test4": (0.8, 0.9)}
REAL_GAPS_S = (1.0, 3.0, 6.0)
REAL_PLACES = {"outage30": (52.0, 60.0, 68.0), "outages3x15": (30.0, 55.0)}
STEPS_S = (-3.0, -120.0, -3600.0, 120.0)      # negative: ahead


def _run(messages, config) -> list[dict]:
    from services.fusion.engine import FusionEngine

    engine = FusionEngine(config)
    for kind, msg in messages:
        engine.push(kind, msg)
    engine.finish()
    return [item[1] for item in engine.drain() if item[0] == "nav" and item[1]["lat_deg"] is not None]


def _errors(navs, truth):
    """(t_ns, horizontal error m, sigma_h m) of ``navs`` against ``truth`` (t_ns, lat, lon)."""
    t = np.array([n["t_ns"] for n in navs], float)
    lat = np.array([n["lat_deg"] for n in navs])
    lon = np.array([n["lon_deg"] for n in navs])
    sig = np.array([math.hypot(*n["pos_std_ned_m"][:2]) for n in navs])
    t_lat, t_lon = np.interp(t, truth[:, 0], truth[:, 1]), np.interp(t, truth[:, 0], truth[:, 2])
    err = np.hypot((lat - t_lat) * 111_320.0, (lon - t_lon) * 111_320.0 * math.cos(math.radians(lat[0])))
    return t, err, sig


def campaign_walk(job) -> list[dict]:
    """One campaign walk, every gap at every place: the end error's growth and the honesty after."""
    from bus_schema import keys
    from bus_schema.mcap import iter_records, read_metadata
    from services.fusion.engine import FusionConfig
    from services.fusion.offline import scenario_declination_deg

    scenario, seed, tmp, overrides = job
    _, path = write_variant(scenario, seed, Path(tmp) / f"{scenario}-{seed}", {})
    meta = read_metadata(path).get("scenario", [{}])[0]
    records = list(iter_records(path))
    truth = np.array([(m.t_ns, m.lat_deg, m.lon_deg) for m in (r.decode() for r in records if r.topic.endswith("/truth"))],
                     float)
    windows = json.loads(meta.get("gps_windows", "[]"))
    initial = None        # an indoors-only start is given its known position, as the accuracy benchmark does
    if not any(w["condition"] != "absent" and w["start_ns"] <= truth[0, 0] + 1e9 for w in windows):
        start = json.loads(meta["start"])
        initial = (start["lat_deg"], start["lon_deg"], start["h_m"])
    config = FusionConfig(declination_deg=scenario_declination_deg(path) or 0.0, initial_position=initial,
                          **overrides)
    sensor = [(keys.parse(r.topic).name, r) for r in records if keys.parse(r.topic).kind == "sensor"]
    imu = [i for i, (kind, _) in enumerate(sensor) if kind == "imu"]
    _, clean_err, _ = _errors(_run([(k, r.decode()) for k, r in sensor], config), truth)
    out = []
    for place in PLACES[scenario]:
        for gap in GAPS_S:
            first = int(len(imu) * place)
            lost = set(imu[first:first + int(round(gap * 100))])
            back_ns = sensor[imu[first]][1].decode().t_ns
            t, err, sig = _errors(_run([(k, r.decode()) for i, (k, r) in enumerate(sensor) if i not in lost], config),
                                  truth)
            after = t > back_ns
            out.append({"scenario": scenario, "seed": seed, "place": place, "gap_s": gap,
                        "end_growth_m": float(err[-1] - clean_err[-1]),
                        "in_2sigma_after": float(np.mean(err[after] <= 2.0 * sig[after]))})
    return out


def campaign_table(rows: list[dict]) -> dict:
    table = {}
    for scenario in PLACES:
        for gap in GAPS_S:
            sel = [r for r in rows if r["scenario"] == scenario and r["gap_s"] == gap]
            growth = np.array([r["end_growth_m"] for r in sel])
            table[f"{scenario} {gap:g} s"] = {
                "gaps": len(sel), "end_growth_mean_m": float(growth.mean()),
                "end_growth_p90_m": float(np.percentile(growth, 90)), "end_growth_max_m": float(growth.max()),
                "in_2sigma_after_min": float(min(r["in_2sigma_after"] for r in sel))}
    return table


def real_walk(overrides: dict) -> dict:
    """The real walk's outage cases with IMU samples lost inside the outage: the window end's error."""
    from . import realwalk

    walk = realwalk.load_walk()
    table = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case, places in REAL_PLACES.items():
            windows = realwalk.CASES[case]["outages"]
            for at in places:
                holder = next(i for i, (a, b) in enumerate(windows) if a < at <= b)
                for gap in REAL_GAPS_S:
                    res = realwalk.run_case(walk, case, 0, Path(tmp), overrides, imu_lost=((at, at + gap),))
                    end = res["window_ends"][holder]
                    table[f"{case}, {gap:g} s at {at:g} s"] = {
                        "end_error_m": end["end_error_m"], "sigma_h_m": end["sigma_h_m"],
                        "rms_outside_m": res["rms_outside_m"],
                        "gps_refused": res["counters"].get("aid_gps_pos_rejected", 0)}
    return table


def clock_steps(overrides: dict) -> dict:
    """A simulated walk with the CIM's clock stepping 40 s in: the track after the step against the
    same walk without it."""
    from bus_schema import keys
    from bus_schema.mcap import iter_records
    from services.fusion.engine import FusionConfig
    from simulator.batch import write_batch

    at_s, lag_s = 40.0, {"compass": 0.0, "imu": 0.3, "gps": 1.5}
    with tempfile.TemporaryDirectory() as tmp:
        path = write_batch("demo", 7, Path(tmp), duration_s=75.0)
        records = [(keys.parse(r.topic).name, r) for r in iter_records(path) if keys.parse(r.topic).kind == "sensor"]
    config = FusionConfig(declination_deg=2.1, **overrides)
    clean = {n["t_ns"]: n for n in _run([(k, r.decode()) for k, r in records], config)}
    t0 = records[0][1].log_time_ns
    table = {}
    for step_s in STEPS_S:
        messages = []
        for kind, rec in records:
            msg = rec.decode()
            if msg.t_ns - t0 >= (at_s + lag_s[kind]) * 1e9:
                msg.t_ns -= int(step_s * 1e9)
                msg.t_rx_ns -= int(step_s * 1e9)
            messages.append((kind, msg))
        step_ns = int(step_s * 1e9)
        moved = []
        for nav in _run(messages, config):
            same = clean.get(nav["t_ns"] + step_ns)
            if same is not None and nav["t_ns"] + step_ns > t0 + int((at_s + 2.0) * 1e9):
                moved.append(math.hypot((nav["lat_deg"] - same["lat_deg"]) * 111_320.0,
                                        (nav["lon_deg"] - same["lon_deg"]) * 111_320.0
                                        * math.cos(math.radians(nav["lat_deg"]))))
        name = f"{abs(step_s):g} s {'ahead' if step_s < 0 else 'back'}"
        table[name] = {"compared": len(moved), "moved_max_m": max(moved) if moved else None,
                       "moved_mean_m": float(np.mean(moved)) if moved else None}
    return table


def _fmt(value, digits=2):
    return "-" if value is None else f"{value:.{digits}f}"


def _table(title: str, header: list[str], rows: list[list]) -> None:
    print(f"\n{title}")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(str(cell) for cell in row) + " |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.gaps", description=__doc__.splitlines()[0])
    parser.add_argument("--walks", type=int, default=6, help="campaign walks per scenario (default 6)")
    parser.add_argument("--seeds", choices=sorted(SEED_BASE), default="report")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--quick", action="store_true", help="2 walks per scenario")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="FusionConfig override")
    args = parser.parse_args(argv)
    walks = 2 if args.quick else args.walks
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    base = SEED_BASE[args.seeds]
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(scenario, base + i, tmp, overrides) for scenario in PLACES for i in range(walks)]
        with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            rows = [row for walk in pool.map(campaign_walk, jobs) for row in walk]
    campaign = campaign_table(rows)
    _table(f"IMU gaps on campaign walks ({args.seeds} seeds {base}..{base + walks - 1}, {len(PLACES['test3'])} places "
           "each): growth of the end error, m, and the lowest share inside 2 sigma after the gap",
           ["scenario, gap", "gaps", "mean", "p90", "max", "in 2 sigma after (min)"],
           [[name, row["gaps"], _fmt(row["end_growth_mean_m"]), _fmt(row["end_growth_p90_m"]),
             _fmt(row["end_growth_max_m"]), _fmt(row["in_2sigma_after_min"])] for name, row in campaign.items()])
    real = real_walk(overrides)
    _table("IMU gaps on the real walk inside a GNSS outage (RTK input): the window end's error",
           ["case", "error, m", "sigma_h, m", "RMS outside the outages, m", "fixes refused"],
           [[name, _fmt(row["end_error_m"], 1), _fmt(row["sigma_h_m"], 1), _fmt(row["rms_outside_m"]),
             row["gps_refused"]] for name, row in real.items()])
    steps = clock_steps(overrides)
    _table("A step of the CIM's clock 40 s into a simulated walk: the track after it against the walk without it",
           ["step", "outputs compared", "moved max, m", "moved mean, m"],
           [[name, row["compared"], _fmt(row["moved_max_m"]), _fmt(row["moved_mean_m"])] for name, row in steps.items()])
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"gaps-{args.seeds}.json").write_text(json.dumps(
        {"campaign": campaign, "campaign_gaps": rows, "real_walk": real, "clock_steps": steps}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
