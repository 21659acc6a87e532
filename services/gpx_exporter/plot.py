"""PNG of the tracks on a local east/north grid in metres (matplotlib, Agg backend).

Drawn: the gps fixes (dots), the ins and fused tracks (lines), the
simulator's truth when the recording has it (thin black), and the GPS
outages: from Truth ``gps == "absent"`` when truth is present (the truth path
during each outage is overdrawn in a wide orange band), otherwise from gaps
between GPS fixes longer than the segment gap (a dotted line bridges the
gap). Equal axes so a metre is a metre both ways; legend; title with the
unit, the duration and the start time.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geodesy import local_ne_m

from .build import TrackSet


@dataclass(frozen=True)
class TruthPoint:
    t_ns: int
    lat_deg: float
    lon_deg: float
    gps: str


STYLE = {
    "truth": dict(color="black", lw=1.0, ls="-", alpha=0.8, zorder=2),
    "gps": dict(color="tab:blue", marker=".", ms=4, ls="none", alpha=0.8, zorder=4),
    "ins": dict(color="tab:red", lw=1.4, zorder=3),
    "fused": dict(color="tab:green", lw=1.8, zorder=5),
    "smoothed": dict(color="tab:purple", lw=1.6, ls="--", zorder=6),
}


def outages_from_truth(truth: list[TruthPoint]) -> list[tuple[int, int]]:
    """Intervals (t_ns start, end) where the truth says GPS is absent."""
    out, start = [], None
    for p in truth:
        if p.gps == "absent" and start is None:
            start = p.t_ns
        elif p.gps != "absent" and start is not None:
            out.append((start, p.t_ns))
            start = None
    if start is not None:
        out.append((start, truth[-1].t_ns))
    return out


def outages_from_gps(tracks: TrackSet) -> list[tuple[int, int]]:
    """Intervals between consecutive GPS segments (the exporter breaks segments at gaps)."""
    segments = tracks.tracks["gps"].nonempty_segments
    return [(a[-1].t_ns, b[0].t_ns) for a, b in zip(segments, segments[1:])]


def plot(tracks: TrackSet, out: Path, *, truth: list[TruthPoint] | None = None, unit: str = "",
         title_extra: str = "") -> dict:
    """Draw the PNG; returns a short description (outages, extent) for the caller to print."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = truth or []
    ref = None
    if truth:
        ref = (truth[0].lat_deg, truth[0].lon_deg)
    else:
        for name in ("gps", "fused", "ins"):
            segs = tracks.tracks[name].nonempty_segments
            if segs:
                ref = (segs[0][0].lat_deg, segs[0][0].lon_deg)
                break
    if ref is None:
        raise ValueError("nothing to plot: no positions")

    def ne(lats, lons):
        north, east = local_ne_m(np.asarray(lats), np.asarray(lons), ref[0], ref[1])
        return east, north

    fig, ax = plt.subplots(figsize=(9, 8), dpi=110)
    labelled = set()

    extents: dict[str, list] = {}

    def draw(name, east, north, **extra):
        style = dict(STYLE[name])
        style.update(extra)
        label = None if name in labelled else name
        labelled.add(name)
        ax.plot(east, north, label=label, **style)
        extents.setdefault(name, []).append((np.min(east), np.max(east), np.min(north), np.max(north),
                                             east[-1], north[-1]))

    if truth:
        e, n = ne([p.lat_deg for p in truth], [p.lon_deg for p in truth])
        draw("truth", e, n)
    for name in ("gps", "ins", "fused", "smoothed"):
        for seg in tracks.tracks[name].nonempty_segments:
            e, n = ne([p.lat_deg for p in seg], [p.lon_deg for p in seg])
            draw(name, e, n)

    if truth:
        outages = outages_from_truth(truth)
        source = "truth: GPS absent"
        times = np.array([p.t_ns for p in truth])
        te, tn = ne([p.lat_deg for p in truth], [p.lon_deg for p in truth])
        for i, (t0, t1) in enumerate(outages):
            mask = (times >= t0) & (times <= t1)
            ax.plot(te[mask], tn[mask], color="orange", lw=9, alpha=0.35, solid_capstyle="round", zorder=1,
                    label=f"GPS outage ({source})" if i == 0 else None)
            _annotate(ax, te[mask], tn[mask], t0, t1)
    else:
        outages = outages_from_gps(tracks)
        source = "gap in GPS fixes"
        segs = tracks.tracks["gps"].nonempty_segments
        for i, (a, b) in enumerate(zip(segs, segs[1:])):
            e, n = ne([a[-1].lat_deg, b[0].lat_deg], [a[-1].lon_deg, b[0].lon_deg])
            ax.plot(e, n, color="orange", lw=3, ls=":", zorder=1, label=f"GPS outage ({source})" if i == 0 else None)
            _annotate(ax, e, n, a[-1].t_ns, b[0].t_ns)

    zoomed = _zoom(ax, extents)

    t0, t1 = tracks.first_t_ns, tracks.last_t_ns
    if truth:
        t0 = min(t0 or truth[0].t_ns, truth[0].t_ns)
        t1 = max(t1 or truth[-1].t_ns, truth[-1].t_ns)
    duration_s = (t1 - t0) / 1e9 if t0 is not None else 0.0
    start = dt.datetime.fromtimestamp(t0 / 1e9, tz=dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC") if t0 else "?"
    ax.set_title(f"d2s2 {unit or '?'} — {_duration(duration_s)} from {start}"
                 + (f"\n{title_extra}" if title_extra else ""))
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="box" if zoomed else "datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    ax.text(0.99, 0.01, f"origin {ref[0]:.6f}, {ref[1]:.6f}", transform=ax.transAxes, ha="right", va="bottom",
            fontsize=7, color="gray")
    fig.tight_layout()
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(out)
    return {"outages": len(outages), "outage_source": source, "outage_s": [round((b - a) / 1e9, 1) for a, b in outages],
            "duration_s": duration_s}


def _zoom(ax, extents: dict[str, list]) -> bool:
    """Frame truth, gps and fused; a track that wanders far off (an INS-only drift) is clipped and labelled.

    Without this a kilometre of INS drift squeezes the walk into a dot.
    """
    ref = [e for name in ("truth", "gps", "fused", "smoothed") for e in extents.get(name, [])]
    if not ref:
        return False
    x0 = min(e[0] for e in ref); x1 = max(e[1] for e in ref)
    y0 = min(e[2] for e in ref); y1 = max(e[3] for e in ref)
    size = max(x1 - x0, y1 - y0, 20.0)
    pad = 0.25 * size
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    half = size / 2 + pad
    box = (cx - half, cx + half, cy - half, cy + half)
    zoomed = False
    for name, items in extents.items():
        if name in ("truth", "gps", "fused", "smoothed"):
            continue
        far = max(max(box[0] - e[0], e[1] - box[1], box[2] - e[2], e[3] - box[3]) for e in items)
        if far > size:
            east, north = items[-1][4], items[-1][5]
            ax.text(0.01, 0.01, f"{name} leaves the frame: ends at east {east:.0f} m, north {north:.0f} m",
                    transform=ax.transAxes, ha="left", va="bottom", fontsize=8, color=STYLE[name]["color"])
            ax.set_xlim(box[0], box[1])
            ax.set_ylim(box[2], box[3])
            zoomed = True
    return zoomed


def _annotate(ax, east, north, t0_ns: int, t1_ns: int) -> None:
    if len(east) == 0:
        return
    mid = len(east) // 2
    ax.annotate(f"no GPS {(t1_ns - t0_ns) / 1e9:.0f} s", (east[mid], north[mid]), textcoords="offset points",
                xytext=(8, 8), fontsize=8, color="darkorange")


def _duration(seconds: float) -> str:
    if seconds >= 3600:
        return f"{seconds / 3600:.1f} h"
    if seconds >= 120:
        return f"{seconds / 60:.1f} min"
    return f"{seconds:.0f} s"
