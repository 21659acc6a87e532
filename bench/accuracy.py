"""Accuracy benchmark: simulator scenarios x seeds through ``fusion offline``, against the truth.

For every scenario (test1..test4 by default) and seed: write the simulator's
batch file, run the offline engine (``--aiding full`` and ``--aiding ins``)
into an MCAP, read the nav messages back and compare them with the truth:

- ``gps_rms_m`` / ``gps_max_m``: horizontal error of the raw GPS fixes (fix > 0);
- ``ins_rms_m`` / ``ins_max_m``, ``fused_rms_m`` / ``fused_max_m``: horizontal error of
  nav/ins and nav/fused (every NavState after initialisation, truth interpolated);
- ``outage_end``: for every GPS-absent window, the fused error at its end, in m and
  as % of the distance walked during the window; ``start_error_m`` the error it started
  with (the GPS error the filter held) and ``drift_m`` what the window added;
- ``fused_filter_rms_m``: the delayed filter's own position at nav/fused's instants, once it
  gets there (the predictor's accuracy cost is ``fused_rms_m`` against it);
- ``blunder_max_m``: max fused (and GPS) error inside the blunder windows;
- ``in_2sigma``: fraction of (time, axis) with |error| <= 2 sigma on north and east
  (0.954 for a consistent Gaussian filter); ``in_2drms``: fraction with
  horizontal error <= 2 sqrt(sigma_N^2 + sigma_E^2);
- ``median_sigma_h_m``: median of sqrt(sigma_N^2 + sigma_E^2) (DRMS) while GPS is good, and
  ``median_sigma_axis_m`` the same divided by sqrt(2) (per-axis);
- ``nees_rms``: RMS of error/sigma per axis N, E, D (1 for a consistent filter).

Run ``python -m bench.accuracy`` (all, 5 seeds) or ``--seeds 1 --quick``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from bus_schema.mcap import read_metadata

from .evaluate import load, ned_errors, yaw_error_rms_deg
from .ideal import ideal_smoothed_m

OUT = Path(__file__).resolve().parent / "out"
SCENARIOS = ("test1", "test2", "test3", "test4", "test5")
#: a blunder window is scored until this long after its last blunder (the filter's recovery)
BLUNDER_AFTER_NS = 2_000_000_000


def evaluate(batch: Path, out_dir: Path, declination: float | None = None, overrides: dict | None = None,
             aidings: tuple[str, ...] = ("full", "ins")) -> dict:
    from services.fusion.engine import FusionConfig, FusionEngine
    from services.fusion.offline import run_offline, run_smooth, scenario_declination_deg
    from services.fusion.smoother import SmootherLog

    tracks = load(batch)
    truth, gps = tracks.truth, tracks.gps
    meta = read_metadata(batch).get("scenario", [{}])[0]
    dec = scenario_declination_deg(batch) if declination is None else declination
    res: dict = {"file": batch.name}
    # GPS only
    if len(gps):
        en, ee, _ = ned_errors(gps, truth)
        eh = np.hypot(en, ee)
        res["gps_rms_m"], res["gps_max_m"] = float(np.sqrt(np.mean(eh ** 2))), float(eh.max())
    else:
        res["gps_rms_m"] = res["gps_max_m"] = None
    timing = {}
    # an indoors-only start has no GPS fix to align on: give the known start, as an operator would
    windows = json.loads(meta.get("gps_windows", "[]"))
    initial = None
    if not any(w["condition"] != "absent" and w["start_ns"] <= truth[0, 0] + 1e9 for w in windows):
        st = json.loads(meta["start"])
        initial = (st["lat_deg"], st["lon_deg"], st["h_m"])
    res["initial_position"] = initial is not None
    for aiding in aidings:
        out = out_dir / f"{batch.stem}-{aiding}.mcap"
        t0 = time.perf_counter()
        cfg = FusionConfig(aiding=aiding, declination_deg=dec or 0.0, initial_position=initial, **(overrides or {}))
        if aiding == "full":      # forward filter and smoother (fusion smooth): nav/fused and nav/smoothed
            log = SmootherLog()
            engine = FusionEngine(cfg, smoother_log=log)
            engine.prediction_error.filter_track = []
            r = run_smooth(batch, out, cfg, engines=[engine])[0]
            res["smooth_s"], res["smooth_log_mb"] = r.backward_s, r.log_bytes / 1e6
        else:
            engine = FusionEngine(cfg)
            r = run_offline(batch, out, cfg, engine=engine)
        timing[aiding] = (r.imu_samples, time.perf_counter() - t0)
        nav = load(out).nav["fused" if aiding == "full" else "ins"]
        en, ee, ed = ned_errors(nav, truth)
        eh = np.hypot(en, ee)
        pre = "fused" if aiding == "full" else "ins"
        # the output predictor against the delayed filter at the same time
        res[f"{pre}_prediction_rms_m"] = engine.prediction_error.rms_m
        res[f"{pre}_prediction_max_m"] = engine.prediction_error.max_m
        # the delayed filter itself, at the same output instants (what the predictor is pulled toward)
        ft = np.array(engine.prediction_error.filter_track or [], dtype=float).reshape(-1, 3)
        if len(ft):
            fn, fe, _ = ned_errors(ft, truth)
            res[f"{pre}_filter_rms_m"] = float(np.sqrt(np.mean(fn ** 2 + fe ** 2)))
        res[f"{pre}_rms_m"], res[f"{pre}_max_m"] = float(np.sqrt(np.mean(eh ** 2))), float(eh.max())
        sn, se, sd = nav[:, 4], nav[:, 5], nav[:, 6]
        res[f"{pre}_in_2sigma"] = float(np.mean(np.concatenate([np.abs(en) <= 2 * sn, np.abs(ee) <= 2 * se])))
        res[f"{pre}_in_2drms"] = float(np.mean(eh <= 2 * np.hypot(sn, se)))
        res[f"{pre}_nees_rms"] = [float(np.sqrt(np.mean((x / s) ** 2))) for x, s in ((en, sn), (ee, se), (ed, sd))]
        good = np.interp(nav[:, 0], truth[:, 0], truth[:, 5]) > 0.5
        res[f"{pre}_median_sigma_h_good_m"] = float(np.median(np.hypot(sn, se)[good])) if good.any() else None
        res[f"{pre}_median_sigma_axis_good_m"] = (float(np.median(np.hypot(sn, se)[good] / math.sqrt(2.0)))
                                                  if good.any() else None)
        # outages and blunders
        if aiding == "full":
            sm = load(out).nav["smoothed"]
            sn_, se_, _ = ned_errors(sm, truth)
            sh = np.hypot(sn_, se_)
            res["smoothed_rms_m"], res["smoothed_max_m"] = float(np.sqrt(np.mean(sh ** 2))), float(sh.max())
            res["fused_yaw_rms_deg"] = yaw_error_rms_deg(batch, out, "fused")
            res["smoothed_yaw_rms_deg"] = yaw_error_rms_deg(batch, out, "smoothed")
            res["smoothed_in_2sigma"] = float(np.mean(np.concatenate([np.abs(sn_) <= 2 * sm[:, 4],
                                                                      np.abs(se_) <= 2 * sm[:, 5]])))
            outages = []
            # the ideal smoother (perfect dead reckoning, the simulator's GPS model): the GPS's
            # slow error it leaves after averaging every fix, the same at every instant
            session = read_metadata(batch).get("session", [{}])[0]
            ideal_sm = ideal_smoothed_m(batch, json.loads(session.get("config", "{}")))
            for w in json.loads(meta.get("gps_windows", "[]")):
                if w["condition"] != "absent":
                    continue
                a, b = w["start_ns"], w["end_ns"]
                idx = np.flatnonzero((nav[:, 0] >= a) & (nav[:, 0] <= b))
                if len(idx) < 10:
                    continue
                i0, j = idx[0], idx[-1]
                walked = float(np.interp(b, truth[:, 0], truth[:, 4]) - np.interp(a, truth[:, 0], truth[:, 4]))
                si = np.flatnonzero((sm[:, 0] >= a) & (sm[:, 0] <= b))
                outages.append({"start_s": (a - truth[0, 0]) / 1e9, "duration_s": (b - a) / 1e9,
                                "walked_m": walked, "end_error_m": float(eh[j]),
                                "end_error_pct": float(100 * eh[j] / walked) if walked > 1 else None,
                                "max_error_m": float(eh[idx].max()),
                                # what the outage added: the end error less the one it started with
                                # (the GNSS error the filter held when the fixes stopped)
                                "start_error_m": float(eh[i0]),
                                "drift_m": float(math.hypot(en[j] - en[i0], ee[j] - ee[i0])),
                                # the smoother can only use GNSS that comes after the outage
                                "gnss_after": bool(b < truth[-1, 0] - 5e9),
                                "smoothed_max_m": float(sh[si].max()) if len(si) else None,
                                "ideal_smoothed_m": ideal_sm,
                                "smoothed_in_2sigma": float(np.mean(np.concatenate(
                                    [np.abs(sn_[si]) <= 2 * sm[si, 4], np.abs(se_[si]) <= 2 * sm[si, 5]])))
                                if len(si) else None})
            res["outages"] = outages
            blunders = json.loads(meta.get("blunders", "[]"))
            bmax = 0.0
            gmax = 0.0
            for bl in blunders:
                idx = (nav[:, 0] >= bl["start_ns"]) & (nav[:, 0] <= bl["end_ns"] + BLUNDER_AFTER_NS)
                if idx.any():
                    bmax = max(bmax, float(eh[idx].max()))
                if len(gps):
                    gi = (gps[:, 0] >= bl["start_ns"]) & (gps[:, 0] <= bl["end_ns"])
                    if gi.any():
                        n2, e2, _ = ned_errors(gps[gi], truth)
                        gmax = max(gmax, float(np.hypot(n2, e2).max()))
            res["blunders"] = len(blunders)
            res["blunder_fused_max_m"] = bmax if blunders else None
            res["blunder_gps_max_m"] = gmax if blunders else None
        res["walked_m"] = float(truth[-1, 4])
    res["samples_per_s"] = {k: v[0] / v[1] for k, v in timing.items()}
    return res


def _fmt(v, nd=1):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def print_table(results: list[dict]) -> None:
    head = ("file", "walk m", "GPS rms/max", "INS rms/max", "fused rms/max", "blunder F/G max", "outage end m (%)",
            "in2s", "medsig", "nees N/E/D")
    print(" | ".join(head))
    for r in results:
        outs = ", ".join(f"{o['end_error_m']:.1f} ({_fmt(o['end_error_pct'])}%)" for o in r.get("outages", [])) or "-"
        print(" | ".join([
            r["file"], _fmt(r["walked_m"], 0),
            f"{_fmt(r['gps_rms_m'])}/{_fmt(r['gps_max_m'])}",
            f"{_fmt(r['ins_rms_m'])}/{_fmt(r['ins_max_m'])}",
            f"{_fmt(r['fused_rms_m'])}/{_fmt(r['fused_max_m'])}",
            f"{_fmt(r.get('blunder_fused_max_m'))}/{_fmt(r.get('blunder_gps_max_m'))}",
            outs, _fmt(r["fused_in_2sigma"], 3), _fmt(r["fused_median_sigma_h_good_m"], 2),
            "/".join(_fmt(x, 2) for x in r["fused_nees_rms"])]))


def summarize(results: list[dict]) -> dict:
    by: dict = {}
    for r in results:
        by.setdefault(r["file"].rsplit("-s", 1)[0], []).append(r)
    summary = {}
    for name, rs in by.items():
        def mean(key):
            vals = [r[key] for r in rs if r.get(key) is not None]
            return float(np.mean(vals)) if vals else None

        def mx(key):
            vals = [r[key] for r in rs if r.get(key) is not None]
            return float(np.max(vals)) if vals else None
        outs = [o for r in rs for o in r.get("outages", [])]
        summary[name] = {
            "runs": len(rs), "gps_rms_m": mean("gps_rms_m"), "gps_max_m": mx("gps_max_m"),
            "ins_rms_m": mean("ins_rms_m"), "ins_max_m": mx("ins_max_m"),
            "fused_rms_m": mean("fused_rms_m"), "fused_max_m": mx("fused_max_m"),
            "blunder_fused_max_m": mx("blunder_fused_max_m"), "blunder_gps_max_m": mx("blunder_gps_max_m"),
            "outage_end_m_mean": float(np.mean([o["end_error_m"] for o in outs])) if outs else None,
            "outage_end_m_max": float(np.max([o["end_error_m"] for o in outs])) if outs else None,
            "outage_end_pct_mean": float(np.mean([o["end_error_pct"] for o in outs if o["end_error_pct"]])) if outs else None,
            "outage_end_pct_max": float(np.max([o["end_error_pct"] for o in outs if o["end_error_pct"]])) if outs else None,
            "fused_in_2sigma": mean("fused_in_2sigma"), "fused_in_2drms": mean("fused_in_2drms"),
            "fused_median_sigma_h_good_m": mean("fused_median_sigma_h_good_m"),
            "fused_median_sigma_axis_good_m": mean("fused_median_sigma_axis_good_m"),
            "fused_nees_rms_max": [float(np.max([r["fused_nees_rms"][i] for r in rs])) for i in range(3)],
            "fused_nees_rms_min": [float(np.min([r["fused_nees_rms"][i] for r in rs])) for i in range(3)],
            "fused_prediction_rms_m": mean("fused_prediction_rms_m"),
            "fused_filter_rms_m": mean("fused_filter_rms_m"),
            "fused_prediction_max_m": mx("fused_prediction_max_m"),
            "smoothed_rms_m": mean("smoothed_rms_m"), "smoothed_max_m": mx("smoothed_max_m"),
            "smoothed_in_2sigma": mean("smoothed_in_2sigma"),
            "fused_yaw_rms_deg": mean("fused_yaw_rms_deg"), "smoothed_yaw_rms_deg": mean("smoothed_yaw_rms_deg"),
            # outages with GNSS after them: the smoothed maximum inside against the forward end error
            "smoothed_outages": [(o["end_error_m"], o["smoothed_max_m"], o["smoothed_in_2sigma"],
                                  o.get("ideal_smoothed_m"))
                                 for o in outs if o.get("gnss_after") and o.get("smoothed_max_m") is not None],
            "outages_to_the_end": sum(1 for o in outs if not o.get("gnss_after")),
            "smooth_s_max": mx("smooth_s"), "smooth_log_mb_max": mx("smooth_log_mb"),
        }
    return summary


def print_summary(summary: dict) -> None:
    print("\nscenario | runs | GPS rms/max | INS rms/max | fused rms/max | fused/GPS rms | blunder fused/GPS max | "
          "outage end m mean/max | % mean/max | in 2-sigma | 2DRMS | med sigma_h good | nees N/E/D range | "
          "predictor - filter rms/max | delayed filter rms, /GPS")
    for name, s in summary.items():
        ratio = s["fused_rms_m"] / s["gps_rms_m"] if s["gps_rms_m"] else None
        f_rms = s.get("fused_filter_rms_m")
        f_ratio = f_rms / s["gps_rms_m"] if f_rms is not None and s["gps_rms_m"] else None
        print(" | ".join([name, str(s["runs"]), f"{_fmt(s['gps_rms_m'])}/{_fmt(s['gps_max_m'])}",
                          f"{_fmt(s['ins_rms_m'])}/{_fmt(s['ins_max_m'])}",
                          f"{_fmt(s['fused_rms_m'])}/{_fmt(s['fused_max_m'])}", _fmt(ratio, 2),
                          f"{_fmt(s['blunder_fused_max_m'])}/{_fmt(s['blunder_gps_max_m'])}",
                          f"{_fmt(s['outage_end_m_mean'])}/{_fmt(s['outage_end_m_max'])}",
                          f"{_fmt(s['outage_end_pct_mean'])}/{_fmt(s['outage_end_pct_max'])}",
                          _fmt(s["fused_in_2sigma"], 3), _fmt(s["fused_in_2drms"], 3),
                          _fmt(s["fused_median_sigma_h_good_m"], 2),
                          "/".join(f"{a:.2f}-{b:.2f}" for a, b in zip(s["fused_nees_rms_min"], s["fused_nees_rms_max"])),
                          f"{_fmt(s['fused_prediction_rms_m'], 2)}/{_fmt(s['fused_prediction_max_m'], 2)}",
                          f"{_fmt(f_rms)}, {_fmt(f_ratio, 3)}"]))


def print_smoothing(summary: dict) -> None:
    print("\nsmoother (fusion smooth) | forward rms/max | smoothed rms/max | in 2-sigma forward / smoothed | "
          "yaw error rms deg forward / smoothed | "
          "outages with GNSS after: forward end m / smoothed max inside m / ideal smoother m (worst ratio "
          "smoothed max / forward end) | smoothed max <= 1/2 forward end: met, reachable by the ideal smoother | "
          "smoothed in 2-sigma inside (min) | outages to the end | backward s, log MB (max)")
    for name, s in summary.items():
        so = s["smoothed_outages"]
        worst = max((sm / max(end, 1e-9) for end, sm, *_ in so), default=None)
        triples = ", ".join(f"{end:.1f}/{sm:.1f}/{_fmt(ideal)}" for end, sm, _, ideal in so) or "-"
        met = sum(sm <= 0.5 * end for end, sm, *_ in so)
        reachable = sum(ideal is not None and ideal <= 0.5 * end for end, _, _, ideal in so)
        inside = min((i2 for _, _, i2, _ in so if i2 is not None), default=None)
        print(" | ".join([name, f"{_fmt(s['fused_rms_m'])}/{_fmt(s['fused_max_m'])}",
                          f"{_fmt(s['smoothed_rms_m'])}/{_fmt(s['smoothed_max_m'])}",
                          f"{_fmt(s['fused_in_2sigma'], 3)} / {_fmt(s['smoothed_in_2sigma'], 3)}",
                          f"{_fmt(s.get('fused_yaw_rms_deg'), 2)} / {_fmt(s.get('smoothed_yaw_rms_deg'), 2)}",
                          f"{triples} ({_fmt(worst, 2)})",
                          f"{met} of {len(so)}, {reachable} of {len(so)}" if so else "-",
                          _fmt(inside, 3), str(s["outages_to_the_end"]),
                          f"{_fmt(s['smooth_s_max'], 2)}, {_fmt(s['smooth_log_mb_max'], 0)}"]))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.accuracy", description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--seeds", type=int, default=None, help="seeds 1..N (default 5, 1 with --quick)")
    parser.add_argument("--first-seed", type=int, default=1,
                        help="seeds FIRST..FIRST+N-1 (tune on 101.., report 1..: keep them apart)")
    parser.add_argument("--quick", action="store_true", help="first 240 s of each scenario only")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a FusionConfig value (tuning experiments)")
    args = parser.parse_args(argv)
    if args.seeds is None:
        args.seeds = 1 if args.quick else 5
    overrides = {}
    for item in args.set:
        name, _, value = item.partition("=")
        overrides[name] = json.loads(value)
    from simulator.batch import write_batch

    work = args.out / "accuracy"
    work.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.scenarios:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            try:
                batch = write_batch(name, seed, work / "in", duration_s=240.0 if args.quick else None)
            except Exception as exc:  # a scenario the simulator does not ship (yet)
                print(f"{name} seed {seed}: cannot simulate: {exc}", file=sys.stderr)
                break
            results.append(evaluate(batch, work, overrides=overrides))
            print_table(results[-1:])
    summary = summarize(results)
    print()
    print_table(results)
    print_summary(summary)
    print_smoothing(summary)
    out = args.out / ("accuracy-quick.json" if args.quick else "accuracy.json")
    out.write_text(json.dumps({"runs": results, "summary": summary}, indent=1))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
