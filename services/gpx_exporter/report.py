"""Mission report: one self-contained HTML page for a whole team's recording (after-action review).

``gpx-exporter IN.mcap [SMOOTHED.mcap ...] --report OUT.html``: every unit of
the recording(s) on one local map (the smoothed track from ``fusion smooth``
and the forward ``fused`` track, GPS outages marked), and per unit the
distance walked, the time without GPS, sigma over time, time per mode, the
aids' rejections by reason, alarms with their positions, link gaps (holes in
the unit's recorded nav stream longer than ``gap_s``), and the recorder's
counters. Pictures are matplotlib PNGs embedded as data URIs; no script, no
network: it opens from a USB stick in any browser.
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import io
import json
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bus_schema import codec, keys
from bus_schema.mcap import read_metadata, read_recording, topics
from bus_schema.messages import RERUN_SRCS, AidReport, Alert, GpsFix, Health, NavState

from .build import warn_damaged

LINK_GAP_S = 2.0


@dataclass
class UnitLog:
    """What the report needs of one unit, read once from the files."""

    unit: str
    fused: list = field(default_factory=list)       # (t_ns, lat, lon, sigma_h, mode, dist_m)
    smoothed: list = field(default_factory=list)    # (t_ns, lat, lon, sigma_h)
    gps: list = field(default_factory=list)         # (t_ns, lat, lon)
    aids: Counter = field(default_factory=Counter)  # (aid, outcome) -> n
    fused_by_src: dict = field(default_factory=lambda: defaultdict(list))   # src -> fused rows
    aids_by_src: dict = field(default_factory=lambda: defaultdict(Counter))  # src -> (aid, outcome) -> n
    alerts: list = field(default_factory=list)      # (t_ns, kind, reason, lat, lon): pass-monitor's Alerts,
                                                    # each change of kind once (not its repeats)
    health: dict = field(default_factory=dict)      # service -> last counters


def read(paths: list[Path]) -> tuple[dict[str, UnitLog], dict]:
    """Units of the recordings and the files' metadata (by name)."""
    units: dict[str, UnitLog] = {}
    meta: dict = defaultdict(list)
    for path in paths:
        try:
            for name, records in read_metadata(path).items():
                meta[name].extend(records)
        except Exception:  # a file without readable metadata still has its messages
            pass
    damaged: dict = {}
    fused = sorted({t for path in paths for t in topics(path) if t.endswith("/nav/fused")})
    # across a step back of the CIM's clock (its nav repeats a stretch of time) read as recorded, in order
    stepped, records = read_recording(paths, clock_topics=fused, damaged=damaged)
    for rec in records:
        try:
            key = keys.parse(rec.topic)
        except ValueError:
            continue
        log = units.get(key.unit)
        if log is None:
            log = units[key.unit] = UnitLog(key.unit)
        try:
            if key.kind == "nav" and key.name in ("fused", "smoothed"):
                m = codec.decode(NavState, rec.data)
                if m.lat_deg is None or m.mode == "initializing":
                    continue
                s_h = float(np.hypot(m.pos_std_ned_m[0], m.pos_std_ned_m[1]))
                if key.name == "fused":
                    log.fused_by_src[m.src].append((m.t_ns, m.lat_deg, m.lon_deg, s_h, m.mode, m.dist_m))
                else:
                    log.smoothed.append((m.t_ns, m.lat_deg, m.lon_deg, s_h))
            elif key.kind == "sensor" and key.name == "gps":
                m = codec.decode(GpsFix, rec.data)
                if m.fix and m.lat_deg is not None:
                    log.gps.append((m.t_ns, m.lat_deg, m.lon_deg))
            elif key.kind == "aid":
                m = codec.decode(AidReport, rec.data)
                outcome = "fused" if m.fused else f"refused ({m.reason or 'gate'})" if m.rejected else "skipped"
                log.aids_by_src[m.src][(m.aid, outcome)] += 1
            elif key.kind == "alert":
                m = codec.decode(Alert, rec.data)
                log.alerts.append((m.t_ns, m.kind, m.reason, m.lat_deg, m.lon_deg))
            elif key.kind == "health":
                m = codec.decode(Health, rec.data)
                log.health[m.service] = m.counters
        except codec.MessageError:
            continue
    for path, skipped in damaged.items():
        warn_damaged(path, skipped)
    for log in units.values():
        _choose_fusion(log)
        if not stepped:     # several files: one time order (across a clock step, the order recorded)
            log.fused.sort()
            log.smoothed.sort()
            log.gps.sort()
        log.alerts = _changes(sorted(log.alerts, key=lambda a: a[0]))
    return {u: log for u, log in sorted(units.items()) if log.fused or log.smoothed}, dict(meta)


def _choose_fusion(log: UnitLog) -> None:
    """The fused track and the aid reports of the unit's own fusion.

    A smoothed file holds its forward run's ``nav/fused`` and aid reports too
    (src ``fusion-smooth``), ``fusion offline``'s output is a re-run as well
    (``RERUN_SRCS``), and the INS-only reference (``fusion-ins``) reports its
    zero-velocity updates on the same keys as the fusion. The report shows what
    the unit's fusion did (every instance of it, across restarts); a re-run only
    where the recordings have no fusion of their own.
    """
    live = {src for src in log.fused_by_src if src not in RERUN_SRCS}
    chosen = live or set(log.fused_by_src)
    log.fused = [row for src in chosen for row in log.fused_by_src[src]]
    log.aids = Counter()
    for src, counts in log.aids_by_src.items():
        if src in chosen:
            log.aids.update(counts)


def _changes(alerts: list) -> list:
    """Each alert when its kind changes (an active alert is repeated every few seconds on the bus)."""
    out = []
    for a in alerts:
        if not out or out[-1][1] != a[1]:
            out.append(a)
    return out


# -- numbers ------------------------------------------------------------------------------------------------------

def _ne(lat, lon, lat0: float, lon0: float):
    from geodesy import local_ne_m
    return local_ne_m(np.asarray(lat, float), np.asarray(lon, float), lat0, lon0)


def mode_seconds(fused: list) -> dict[str, float]:
    """Seconds spent in each mode (each NavState holds until the next; the last one is not counted)."""
    out: Counter = Counter()
    for a, b in zip(fused, fused[1:]):
        out[a[4]] += (b[0] - a[0]) * 1e-9
    return dict(out)


def link_gaps(fused: list, gap_s: float = LINK_GAP_S) -> list[tuple[int, float]]:
    """(start t_ns, seconds) of each hole in the recorded nav stream longer than ``gap_s``."""
    return [(a[0], (b[0] - a[0]) * 1e-9) for a, b in zip(fused, fused[1:]) if (b[0] - a[0]) * 1e-9 > gap_s]


def outages(fused: list) -> list[tuple[int, int]]:
    """(start, end) t_ns of each stretch without a fused GPS position (mode dead_reckoning)."""
    spans, start = [], None
    for row in fused:
        dr = row[4] == "dead_reckoning"
        if dr and start is None:
            start = row[0]
        elif not dr and start is not None:
            spans.append((start, row[0]))
            start = None
    if start is not None:
        spans.append((start, fused[-1][0]))
    return spans


# -- pictures -----------------------------------------------------------------------------------------------------

def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def team_map(units: dict[str, UnitLog]) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(units.values()))
    ref = (first.smoothed or first.fused)[0]
    lat0, lon0 = ref[1], ref[2]
    fig, ax = plt.subplots(figsize=(9, 7), dpi=100)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (unit, log) in enumerate(units.items()):
        c = colors[i % len(colors)]
        if log.fused:
            f = np.array([r[:3] for r in log.fused])
            n, e = _ne(f[:, 1], f[:, 2], lat0, lon0)
            ax.plot(e, n, color=c, lw=0.8, alpha=0.45, label=f"{unit} fused")
            t = f[:, 0]
            for a, b in outages(log.fused):
                m = (t >= a) & (t <= b)
                # wide enough to show round the smoothed track drawn over it
                ax.plot(e[m], n[m], color=c, lw=8.0, alpha=0.2, solid_capstyle="round", zorder=1)
        if log.smoothed:
            s = np.array(log.smoothed)
            n, e = _ne(s[:, 1], s[:, 2], lat0, lon0)
            ax.plot(e, n, color=c, lw=1.8, label=f"{unit} smoothed")
            ax.plot(e[-1:], n[-1:], "o", color=c)
        for t_ns, kind, _, lat, lon in log.alerts:
            if lat is not None and kind in ("alarm", "manual"):
                n, e = _ne([lat], [lon], lat0, lon0)
                ax.plot(e, n, "X", color="red", ms=12)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east, m")
    ax.set_ylabel("north, m")
    ax.grid(alpha=0.3)
    ax.set_title("team tracks (thick pale: without GPS; dot: last position; X: alarm)")
    ax.legend(fontsize=8, ncol=2)
    return _png(fig)


def sigma_plot(log: UnitLog) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 2.6), dpi=100)
    t0 = (log.fused or log.smoothed)[0][0]
    if log.fused:
        f = np.array([r[:4] for r in log.fused])
        ax.plot((f[:, 0] - t0) * 1e-9, f[:, 3], label="fused sigma_h")
        for a, b in outages(log.fused):
            ax.axvspan((a - t0) * 1e-9, (b - t0) * 1e-9, color="grey", alpha=0.2)
    if log.smoothed:
        s = np.array(log.smoothed)
        ax.plot((s[:, 0] - t0) * 1e-9, s[:, 3], label="smoothed sigma_h")
    ax.set_xlabel("s from start")
    ax.set_ylabel("m")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("horizontal one-sigma (grey: without GPS)")
    return _png(fig)


# -- the page -----------------------------------------------------------------------------------------------------

def _t(t_ns: int) -> str:
    return dt.datetime.fromtimestamp(t_ns / 1e9, dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def _table(rows: list[tuple], head: tuple) -> str:
    if not rows:
        return '<p class="none">none</p>'
    th = "".join(f"<th>{html.escape(str(h))}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def render(units: dict[str, UnitLog], meta: dict, sources: list[str]) -> str:
    if not units:
        raise ValueError("no unit with nav/fused or nav/smoothed in the recording")
    parts = []
    for unit, log in units.items():
        rows = log.fused or log.smoothed
        start, end = rows[0][0], rows[-1][0]
        modes = mode_seconds(log.fused)
        dist = log.fused[-1][5] if log.fused else 0.0
        without = modes.get("dead_reckoning", 0.0)
        gaps = link_gaps(log.fused)
        aid_rows = sorted((aid, outcome, n) for (aid, outcome), n in log.aids.items())
        alarm_rows = [(_t(t), kind, reason, "-" if lat is None else f"{lat:.6f}, {lon:.6f}")
                      for t, kind, reason, lat, lon in log.alerts]
        last = rows[-1]
        parts.append(f"""
<section class="unit" data-unit="{html.escape(unit)}" id="unit-{html.escape(unit)}">
<h2>{html.escape(unit)}</h2>
<p class="span">{_t(start)} to {_t(end)} ({(end - start) * 1e-9 / 60:.1f} min); last position
{last[1]:.6f}, {last[2]:.6f}</p>
<div class="numbers">
<p class="distance">distance walked: <b>{dist:.0f} m</b></p>
<p class="indoors">time without GPS (dead reckoning, as indoors): <b>{without / 60:.1f} min</b>
in {_count(len(outages(log.fused)), "stretch", "stretches")}</p>
<p class="tracks">track points: {len(log.fused)} fused, {len(log.smoothed)} smoothed, {len(log.gps)} GPS fixes</p>
</div>
<h3>Accuracy over time</h3>
<img class="sigma" alt="sigma over time of {html.escape(unit)}" src="{sigma_plot(log)}">
<h3>Modes</h3>
<div class="modes">{_table([(m, f"{s:.0f} s", f"{100 * s / max(sum(modes.values()), 1e-9):.0f} %")
                          for m, s in sorted(modes.items(), key=lambda kv: -kv[1])], ("mode", "time", "share"))}</div>
<h3>Aids: fused and refused</h3>
<div class="aids">{_table(aid_rows, ("aid", "outcome", "count"))}</div>
<h3>Alarms</h3>
<div class="alarms">{_table(alarm_rows, ("time", "kind", "reason", "position")) if alarm_rows else
                     '<p class="none">none recorded</p>'}</div>
<h3>Link gaps (recorded nav stream silent more than {LINK_GAP_S:.0f} s)</h3>
<div class="gaps">{_table([(_t(t), f"{s:.1f} s") for t, s in gaps], ("from", "length"))}</div>
</section>""")
    rec_rows = []
    for record in meta.get("summary", []):
        for k in ("messages", "bad_messages", "dropped", "lost_total", "duplicates_total", "reordered_total"):
            if k in record:
                rec_rows.append((k, record[k]))
    for unit, log in units.items():
        for svc, counters in sorted(log.health.items()):
            if svc.startswith("recorder"):
                for k, v in sorted(counters.items()):
                    rec_rows.append((f"{unit} {svc}: {k}", v))
    # the recorder writes a session record as each file opens, when it may not have heard a unit yet:
    # the units come from the file's summary, written as it closes (a file cut by a power loss has none)
    summary_units = sorted({u for r in meta.get("summary", []) for u in r.get("units", "").split(",") if u})
    sessions = [(r.get("start_time_utc", r.get("start_time", "")), r.get("software_version", r.get("version", "")),
                 r.get("units") or ",".join(summary_units)) for r in meta.get("session", [])]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>d2s2 mission report</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; max-width: 62em; color: #222; }}
section {{ border-top: 2px solid #ccc; margin-top: 1.5em; }}
table {{ border-collapse: collapse; margin: 0.4em 0; }}
td, th {{ border: 1px solid #ccc; padding: 0.2em 0.6em; text-align: left; }}
img {{ max-width: 100%; }}
.none {{ color: #777; }}
</style></head><body>
<h1>Mission report</h1>
<p class="sources">from {html.escape(", ".join(sources))}; {_count(len(units), "unit", "units")}: {html.escape(", ".join(units))}</p>
<section id="team-map"><h2>Team map</h2>
<img class="map" alt="team tracks" src="{team_map(units)}"></section>
{"".join(parts)}
<section id="recorder"><h2>Recording</h2>
<div class="sessions">{_table(sessions, ("session start", "software", "units"))}</div>
<div class="counters">{_table(rec_rows, ("counter", "value"))}</div>
</section>
<script type="application/json" id="report-data">{_script_json({"units": list(units)})}</script>
</body></html>
"""


def _script_json(value) -> str:
    """JSON for a ``<script type="application/json">`` block: a browser does not decode entities
    there, so it is not HTML-escaped; ``<`` is escaped the JSON way instead, so that no unit name
    can close the element."""
    return json.dumps(value).replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def write_report(paths: list[Path], out: Path) -> dict:
    units, meta = read(paths)
    page = render(units, meta, [p.name for p in paths])
    out.write_text(page, encoding="utf-8")
    return {"units": list(units), "bytes": len(page)}
