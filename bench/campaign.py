"""Robustness campaign: the accuracy goals on randomised walks, devices and GNSS, worst decile.

The filter was tuned on the simulator's four scenarios; this asks whether it
holds on walks it was not tuned on. For every scenario (test1..test4), ``--walks``
variants are drawn, each from its own seed, with what the filter must not
assume randomised around the scenario:

- gait: cadence 1.6-2.2 Hz, bob 12-35 mm, sway 10-40 mm, surge, pitch / roll /
  yaw oscillation, the box's mounting pitch 0-8 deg and yaw -8..8 deg off the
  walking direction (and so the step length for a given bounce: the step law);
- the walk: each segment's speed x0.8-1.2 and turn x0.8-1.2;
- GNSS: error sigma x0.7-1.4, correlation time 20-120 s, Doppler speed noise x0.7-2 (0.06-0.16 m/s
  in good conditions), correlated over 0-1 s, and the receiver's rate: 1, 2, 4, 5 or 10 Hz;
- magnetic disturbances indoors: strength x0.5-2;
- temperature (the gyro bias drifts with it): start 0-25 degC, rise 0-15 degC;
- the IMU's biases, scale factors and noise: drawn by the simulator from the
  datasheet ranges for each seed.

Tuning seeds (``--seeds tune``: 1000+) and reporting seeds (``--seeds report``:
2000+, the default) are kept apart. The table gives, per scenario, the worst
decile (90th percentile of errors, 10th of consistency) against the goals, and
columns that say how much of a miss is the filter's:

- ``ideal/GPS``: the ideal filter (:mod:`.ideal`: perfect dead reckoning, the
  simulator's GPS error model) on the same walks. The simulated receiver's
  error is all slow (Gauss-Markov, 20-120 s here), so where this is above a goal
  the goal asks to beat the ideal filter. It is blind to one thing the simulator
  does and no receiver tells: a change of condition (good to degraded) scales the same
  slow error, so the fixes of two conditions would give the offset away. Knowing that,
  test1's ideal/GPS p90 is 0.12, test4's outage end 2.0 m; blind, 0.26 and 6.0 m
  (report seeds), and these and the blunder and outage columns are the blind filter's;
- ``ideal in 2-sigma p10``: the exact model's own consistency, on walks with GPS
  throughout. It is consistent by construction, so over many walks 0.954; but a
  walk's slow error can sit near 2 sigma for most of it, and the worst decile of a
  consistent filter falls below 0.9 there: a goal above this column asks for a sigma
  wider than the truth's model;
- ``ideal blunder max``: the ideal filter's largest error inside the blunder windows (it
  knows the blunders and skips them): what the fused track's "blunders max" could be there;
- ``ideal outage end``: the ideal filter's error when the fixes stop (with perfect
  dead reckoning, its error at the outage's end): the GNSS error any filter carries
  into the outage;
- ``outage drift``: the end-of-outage error less the GPS error the filter held when
  the fixes stopped (what dead reckoning added), % of the distance walked in it.

A second table gives the means per receiver rate, to show whether the filter holds at 10 Hz as it
does at 1 Hz.

    python -m bench.campaign [--walks 50] [--seeds report|tune] [--scenarios ...] [--jobs N] [--quick]
                             [--pin GAIT_FIELD=VALUE | --pin disturbance_scale=0]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from .accuracy import OUT, SCENARIOS, evaluate
from .evaluate import load, ned_errors
from .ideal import ideal_blunder_max, ideal_error_before, ideal_gps_in_2sigma, ideal_gps_rms

SEED_BASE = {"tune": 1000, "report": 2000}
SCENARIO_DIR = Path(__file__).resolve().parent.parent / "simulator" / "scenarios"


def randomise(base: dict, rng: np.random.Generator, pin: dict | None = None) -> dict:
    """One variant of a scenario file's contents; ``pin`` holds gait fields at a value (to see what
    costs), and ``disturbance_scale`` the magnetic disturbances' strength factor (0: a clean field)."""
    sc = copy.deepcopy(base)
    pin = dict(pin or {})
    dist_scale = pin.pop("disturbance_scale", None)
    u = rng.uniform
    sc["gait"] = dict(sc.get("gait", {}), step_hz=u(1.6, 2.2), bob_m=u(0.012, 0.035), sway_m=u(0.01, 0.04),
                      surge_m=u(0.005, 0.02), pitch_deg=u(0.5, 3.0), roll_deg=u(0.5, 3.0), yaw_deg=u(1.0, 5.0),
                      mount_pitch_deg=u(0.0, 8.0), mount_yaw_deg=u(-8.0, 8.0))
    sc["gait"].update(pin)
    for seg in sc["walk"]:
        if seg.get("speed_mps"):
            seg["speed_mps"] = float(np.clip(seg["speed_mps"] * u(0.8, 1.2), 0.3, 2.5))
        if seg.get("turn_deg"):
            seg["turn_deg"] = seg["turn_deg"] * u(0.8, 1.2)
    gps = sc.setdefault("gps", {})
    scale, tau = u(0.7, 1.4), u(20.0, 120.0)
    from simulator.scenario import DEGRADED_DEFAULT, GOOD_DEFAULT, GPS_BAUDS, GPS_EPOCH_BYTES, GPS_RATES_HZ

    for cond, default in (("good", GOOD_DEFAULT), ("degraded", DEGRADED_DEFAULT)):
        model = dict(gps.get(cond, {}))
        model["sigma_h_m"] = model.get("sigma_h_m", default.sigma_h_m) * scale
        model["sigma_v_m"] = model.get("sigma_v_m", default.sigma_v_m) * scale
        model["tau_s"] = tau
        gps[cond] = model
    mag = sc.setdefault("magnetic", {})
    for dist in mag.get("disturbances", []):
        scale = u(0.5, 2.0)                     # drawn either way: the rest of the walk stays the same
        dist["strength_ut"] = dist["strength_ut"] * (scale if dist_scale is None else dist_scale)
    start = u(0.0, 25.0)
    sc["temperature"] = dict(sc.get("temperature", {}), start_c=start, end_c=start + u(0.0, 15.0),
                             tau_s=u(150.0, 600.0))
    # drawn last, so that everything above is drawn as it was before the receiver's speed noise was
    speed = u(0.7, 2.0)
    for cond, default in (("good", GOOD_DEFAULT), ("degraded", DEGRADED_DEFAULT)):
        gps[cond]["speed_sigma_mps"] = gps[cond].get("speed_sigma_mps", default.speed_sigma_mps) * speed
    # the receiver's rate (at the smallest standard baud its sentences fit in) and how long its
    # velocity noise stays correlated: drawn after the rest, which stays as it was drawn before
    gps["rate_hz"] = float(GPS_RATES_HZ[rng.integers(len(GPS_RATES_HZ))])
    gps["baud"] = next(b for b in GPS_BAUDS if GPS_EPOCH_BYTES * gps["rate_hz"] <= b / 10.0
                       and b >= gps.get("baud", 0))
    gps["speed_tau_s"] = u(0.0, 1.0)
    return sc


def write_variant(name: str, seed: int, work: Path, pin: dict) -> tuple[dict, Path]:
    """The scenario's variant for ``seed`` and its simulated recording, in ``work``."""
    from simulator.batch import write_batch

    variant = randomise(json.loads((SCENARIO_DIR / f"{name}.json").read_text()), np.random.default_rng(seed), pin)
    work.mkdir(parents=True, exist_ok=True)
    path = work / f"{name}.json"
    path.write_text(json.dumps(variant))
    return variant, write_batch(str(path), seed, work)


def run_walk(args: tuple[str, int, str, dict, dict]) -> dict:
    name, seed, workdir, overrides, pin = args
    work = Path(workdir) / f"{name}-{seed}"
    variant, batch = write_variant(name, seed, work, pin)
    res = evaluate(batch, work, overrides=overrides, aidings=("full",))
    # accuracy: the ideal filter blind to the simulator's scaling of one slow error across
    # conditions (a real receiver's user cannot know it); consistency: the exact model's own
    res["ideal_rms_m"] = ideal_gps_rms(batch, variant, blind=True)
    res["ideal_blunder_max_m"] = ideal_blunder_max(batch, variant, blind=True)
    # the ideal filter's consistency, comparable where GPS runs through the walk
    res["ideal_in_2sigma"] = None if res.get("outages") else ideal_gps_in_2sigma(batch, variant)
    # what an outage's end error cannot go below: the GNSS error the ideal filter carries into it
    t_first = load(batch).truth[0, 0]
    for o in res.get("outages", []):
        o["ideal_end_error_m"] = ideal_error_before(batch, variant, t_first + o["start_s"] * 1e9, blind=True)
    for f in work.iterdir():
        f.unlink()
    work.rmdir()
    res.update(scenario=name, seed=seed, mount_yaw_deg=variant["gait"]["mount_yaw_deg"],
               gps_rate_hz=variant["gps"]["rate_hz"], speed_tau_s=variant["gps"]["speed_tau_s"])
    return res


def cut_recording(src: Path, dst: Path, on_ns: int) -> None:
    """``src`` as a unit switched on at ``on_ns`` would have recorded it: no sensor message before
    then (the truth and the metadata stay, for scoring)."""
    from bus_schema import keys
    from bus_schema.mcap import BusMcapWriter, iter_records, read_metadata

    with BusMcapWriter(dst) as writer:
        for name, records in read_metadata(src).items():
            for rec in records:
                writer.add_metadata(name, rec)
        for rec in iter_records(src):
            try:
                sensor = keys.parse(rec.topic).kind == "sensor"
            except ValueError:
                sensor = False
            if sensor and rec.log_time_ns < on_ns:
                continue
            writer.write_bytes(rec.topic, rec.data, log_time_ns=rec.log_time_ns,
                               publish_time_ns=rec.publish_time_ns, type_name=rec.type_name)


SWITCH_ON_SETTLE_S = 30.0


def run_switch_on(args: tuple[str, int, str, dict, dict]) -> dict:
    """A unit switched on while its wearer walks (test2's variant for this seed, good GNSS): the
    moment drawn among the walking ones; scored from 30 s after it (the time allowed to converge)
    against GNSS alone over the same span. "Diverged": the error afterwards ever above twice the
    worst GNSS error of that span plus 5 m (a filter that lost itself, not one merely worse)."""
    from bus_schema import codec, keys
    from bus_schema.mcap import iter_records
    from bus_schema.messages import NavState
    from services.fusion.engine import FusionConfig
    from services.fusion.offline import run_offline, scenario_declination_deg

    name, seed, workdir, overrides, pin = args
    work = Path(workdir) / f"switch-{name}-{seed}"
    variant, batch = write_variant(name, seed, work, pin)
    truth = load(batch).truth
    t_s = (truth[:, 0] - truth[0, 0]) * 1e-9
    speed = np.gradient(truth[:, 4], t_s)
    walking = np.flatnonzero((speed > 0.8) & (t_s > 5.0) & (t_s < t_s[-1] - 2 * SWITCH_ON_SETTLE_S))
    on_ns = int(truth[np.random.default_rng([seed, 7]).choice(walking), 0])
    cut, out = work / "cut.mcap", work / "out.mcap"
    cut_recording(batch, cut, on_ns)
    cfg = FusionConfig(declination_deg=scenario_declination_deg(batch) or 0.0, **(overrides or {}))
    run_offline(cut, out, cfg)
    nav = []
    for rec in iter_records(out):
        key = keys.parse(rec.topic)
        if key.kind == "nav" and key.name == "fused":
            m = codec.decode(NavState, rec.data)
            if m.mode != "initializing" and m.lat_deg is not None:
                nav.append((m.t_ns, m.lat_deg, m.lon_deg))
    nav = np.array(nav)
    settled = on_ns + SWITCH_ON_SETTLE_S * 1e9
    after = nav[:, 0] >= settled
    en, ee, _ = ned_errors(nav[after], truth)
    eh = np.hypot(en, ee)
    gps = load(cut).gps
    gps = gps[gps[:, 0] >= settled]
    gn, ge, _ = ned_errors(gps, truth)
    gh = np.hypot(gn, ge)
    ideal = ideal_gps_rms(cut, variant, score_from_ns=settled, blind=True)
    for f in work.iterdir():
        f.unlink()
    work.rmdir()
    return {"scenario": name, "seed": seed, "on_s": float((on_ns - truth[0, 0]) * 1e-9),
            "first_nav_after_s": float((nav[0, 0] - on_ns) * 1e-9) if len(nav) else None,
            "rms_m": float(np.sqrt(np.mean(eh ** 2))), "max_m": float(eh.max()),
            "gps_rms_m": float(np.sqrt(np.mean(gh ** 2))), "gps_max_m": float(gh.max()),
            "better_than_gps": bool(np.sqrt(np.mean(eh ** 2)) < np.sqrt(np.mean(gh ** 2))),
            "ideal_rms_m": ideal, "ideal_better_than_gps": bool(ideal < np.sqrt(np.mean(gh ** 2))),
            "diverged": bool(eh.max() > 2.0 * gh.max() + 5.0)}


SWITCH_ON_SCENARIO = "test2"


def switch_on_summary(rows: list[dict]) -> dict:
    ratio = [r["rms_m"] / r["gps_rms_m"] for r in rows]
    return {"walks": len(rows), "first_nav_after_s_max": max(r["first_nav_after_s"] for r in rows),
            "better_than_gps": sum(r["better_than_gps"] for r in rows), "diverged": sum(r["diverged"] for r in rows),
            "ideal_better_than_gps": sum(r["ideal_better_than_gps"] for r in rows),
            "rms_over_gps_median": float(np.median(ratio)), "rms_over_gps_p90": float(np.percentile(ratio, 90))}


def print_switch_on(s: dict) -> None:
    print(f"\nswitched on while walking ({SWITCH_ON_SCENARIO} variants, a walking moment per seed; scored from "
          f"{SWITCH_ON_SETTLE_S:.0f} s after): first position after at most {s['first_nav_after_s_max']:.1f} s; "
          f"better than GNSS alone in {s['better_than_gps']} of {s['walks']} "
          f"(goal: 4 in 5; the ideal filter: {s['ideal_better_than_gps']}); diverged in {s['diverged']}; "
          f"fused / GNSS RMS median {s['rms_over_gps_median']:.2f}, "
          f"p90 {s['rms_over_gps_p90']:.2f}")


def worst_decile(results: list[dict]) -> dict:
    def p(values, q):
        vals = [v for v in values if v is not None]
        return float(np.percentile(vals, q)) if vals else None

    ends_m = [o["end_error_m"] for r in results for o in r.get("outages", [])]
    ends_pct = [o["end_error_pct"] for r in results for o in r.get("outages", [])]
    drift_pct = [100 * o["drift_m"] / o["walked_m"] for r in results for o in r.get("outages", []) if o["walked_m"] > 1]
    return {
        "walks": len(results),
        "fused_over_gps_p90": p([r["fused_rms_m"] / r["gps_rms_m"] if r.get("gps_rms_m") else None for r in results], 90),
        # the ideal filter (perfect dead reckoning, exact GPS error model) on the same walks
        "ideal_over_gps_p90": p([r["ideal_rms_m"] / r["gps_rms_m"] if r.get("gps_rms_m") and r.get("ideal_rms_m")
                                 else None for r in results], 90),
        # what the outage added (end error less the GPS error the filter held at its start), % of distance
        "outage_drift_pct_p90": p(drift_pct, 90),
        "outage_end_m_p90": p(ends_m, 90),
        "ideal_outage_end_m_p90": p([o.get("ideal_end_error_m") for r in results for o in r.get("outages", [])], 90),
        "outage_end_pct_p90": p(ends_pct, 90),
        "blunder_max_m_p90": p([r.get("blunder_fused_max_m") for r in results], 90),
        "ideal_blunder_max_m_p90": p([r.get("ideal_blunder_max_m") for r in results], 90),
        "in_2sigma_p10": p([r["fused_in_2sigma"] for r in results], 10),
        "ideal_in_2sigma_p10": p([r.get("ideal_in_2sigma") for r in results], 10),
        "fused_rms_m_p90": p([r["fused_rms_m"] for r in results], 90),
        "worst": {"outage_end_m": max(ends_m, default=None), "in_2sigma": min(r["fused_in_2sigma"] for r in results)},
        # the smoother (fusion smooth), on the outages with GNSS after them (issue 13's goal: the smoothed
        # maximum inside at most half the forward end error, the smoothed sigma honest there)
        **smoother_summary(results),
        "by_rate": by_rate(results),
    }


def by_rate(results: list[dict]) -> dict[float, dict]:
    """Means per receiver rate (about a fifth of the walks each: too few for a decile): whether the
    filter holds at 10 Hz as it does at 1 Hz."""
    def mean(vals):
        return float(np.mean(vals)) if vals else None

    out = {}
    for rate in sorted({r["gps_rate_hz"] for r in results if r.get("gps_rate_hz")}):
        rows = [r for r in results if r.get("gps_rate_hz") == rate]
        out[rate] = {"walks": len(rows),
                     "fused_over_gps": mean([r["fused_rms_m"] / r["gps_rms_m"] for r in rows if r.get("gps_rms_m")]),
                     "blunder_max_m": mean([r["blunder_fused_max_m"] for r in rows if r.get("blunder_fused_max_m")]),
                     "outage_end_m": mean([o["end_error_m"] for r in rows for o in r.get("outages", [])]),
                     "in_2sigma": mean([r["fused_in_2sigma"] for r in rows])}
    return out


def print_by_rate(table: dict[str, dict]) -> None:
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    print("\n| by GNSS rate (means): scenario | rate, Hz | walks | fused/GPS RMS | blunder max m | outage end m "
          "| in 2-sigma |")
    print("|---|---|---|---|---|---|---|")
    for name, row in table.items():
        for rate, m in row.get("by_rate", {}).items():
            print(f"| {name} | {rate:g} | {m['walks']} | {fmt(m['fused_over_gps'])} | {fmt(m['blunder_max_m'])} "
                  f"| {fmt(m['outage_end_m'])} | {fmt(m['in_2sigma'])} |")


def smoother_summary(results: list[dict]) -> dict:
    """Per scenario, over the outages with GNSS after them: how many meet the smoothed-maximum goal,
    how many the ideal smoother could, the smoothed maximum's p90 and the smoothed in-2-sigma p10."""
    outs = [o for r in results for o in r.get("outages", []) if o.get("gnss_after") and o.get("smoothed_max_m")]
    if not outs:
        return {"smoothed_outages": 0}
    return {"smoothed_outages": len(outs),
            "smoothed_goal_met": sum(o["smoothed_max_m"] <= 0.5 * o["end_error_m"] for o in outs),
            "smoothed_goal_reachable": sum(o.get("ideal_smoothed_m") is not None
                                           and o["ideal_smoothed_m"] <= 0.5 * o["end_error_m"] for o in outs),
            "smoothed_max_m_p90": float(np.percentile([o["smoothed_max_m"] for o in outs], 90)),
            "smoothed_in_2sigma_p10": float(np.percentile([o["smoothed_in_2sigma"] for o in outs
                                                           if o.get("smoothed_in_2sigma") is not None], 10))}


GOALS = {  # scenario -> (metric, goal, "<=" or ">=")
    "test1": [("blunder_max_m_p90", 8.0, "<"), ("fused_over_gps_p90", 0.5, "<"), ("in_2sigma_p10", 0.9, ">=")],
    "test2": [("fused_over_gps_p90", 0.7, "<="), ("in_2sigma_p10", 0.9, ">=")],
    "test3": [("outage_end_pct_p90", 3.0, "<"), ("in_2sigma_p10", 0.9, ">=")],
    "test4": [("outage_end_m_p90", 5.0, "<"), ("in_2sigma_p10", 0.9, ">=")],
}


def print_table(table: dict) -> None:
    print("| scenario | walks | fused/GPS RMS p90 | ideal/GPS p90 | outage end m p90 | ideal outage end m p90 "
          "| outage end % p90 "
          "| outage drift % p90 | blunder max m p90 | ideal blunder max m p90 | in 2-sigma p10 "
          "| ideal in 2-sigma p10 | goals |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for name, row in table.items():
        verdicts = []
        for metric, goal, op in GOALS.get(name, []):
            v = row[metric]
            ok = v is not None and (v < goal if op == "<" else v <= goal if op == "<=" else v >= goal)
            verdicts.append(f"{metric.rsplit('_', 1)[0]} {op} {goal:g}: {'met' if ok else 'MISSED'}")
        print(f"| {name} | {row['walks']} | {fmt(row['fused_over_gps_p90'])} | {fmt(row['ideal_over_gps_p90'])} "
              f"| {fmt(row['outage_end_m_p90'])} | {fmt(row['ideal_outage_end_m_p90'])} "
              f"| {fmt(row['outage_end_pct_p90'])} "
              f"| {fmt(row['outage_drift_pct_p90'])} | {fmt(row['blunder_max_m_p90'])} "
              f"| {fmt(row['ideal_blunder_max_m_p90'])} | {fmt(row['in_2sigma_p10'])} "
              f"| {fmt(row['ideal_in_2sigma_p10'])} | {'; '.join(verdicts)} |")
    smoothed = {name: row for name, row in table.items() if row.get("smoothed_outages")}
    if smoothed:
        print("\n| smoother: scenario | outages with GNSS after | smoothed max <= 1/2 forward end: met "
              "| reachable by the ideal smoother | smoothed max m p90 | smoothed in 2-sigma inside p10 |")
        print("|---|---|---|---|---|---|")
        for name, row in smoothed.items():
            print(f"| {name} | {row['smoothed_outages']} | {row['smoothed_goal_met']} | {row['smoothed_goal_reachable']} "
                  f"| {fmt(row['smoothed_max_m_p90'])} | {fmt(row['smoothed_in_2sigma_p10'])} |")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.campaign", description=__doc__.splitlines()[0])
    parser.add_argument("--walks", type=int, default=50, help="walks per scenario (default 50)")
    parser.add_argument("--seeds", choices=sorted(SEED_BASE), default="report")
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--quick", action="store_true", help="10 walks per scenario")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="FusionConfig override")
    parser.add_argument("--no-switch-on", dest="switch_on", action="store_false",
                        help="leave out the switched-on-while-walking walks")
    parser.add_argument("--pin", action="append", default=[], metavar="GAIT_FIELD=VALUE",
                        help="hold a gait field (e.g. mount_yaw_deg=0), or disturbance_scale (0: no magnetic "
                             "disturbance), to see what its randomisation costs")
    args = parser.parse_args(argv)
    walks = 10 if args.quick else args.walks
    overrides = {k: json.loads(v) for k, v in (s.split("=", 1) for s in args.set)}
    base = SEED_BASE[args.seeds]
    with tempfile.TemporaryDirectory() as tmp:
        pin = {k: float(v) for k, v in (s.split("=", 1) for s in args.pin)}
        jobs = [(name, base + i, tmp, overrides, pin) for name in args.scenarios for i in range(walks)]
        with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            results = list(pool.map(run_walk, jobs))
            switch = list(pool.map(run_switch_on, [(SWITCH_ON_SCENARIO, base + i, tmp, overrides, pin)
                                                   for i in range(walks)])) if args.switch_on else []
    table = {name: worst_decile([r for r in results if r["scenario"] == name]) for name in args.scenarios}
    print(f"campaign: {walks} randomised walks per scenario, {args.seeds} seeds {base}..{base + walks - 1}")
    print_table(table)
    print_by_rate(table)
    summary = {"summary": table, "walks": results}
    if switch:
        summary["switch_on"] = {"summary": switch_on_summary(switch), "walks": switch}
        print_switch_on(summary["switch_on"]["summary"])
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / f"campaign-{args.seeds}.json").write_text(json.dumps(summary, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
