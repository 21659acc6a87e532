"""The ideal filter for GNSS alone: what "fused / GNSS-only" could be on one realisation of the error.

A GNSS error that is slow (multipath, atmosphere: Gauss-Markov over tens of
seconds) can only be averaged away over much longer than its correlation
time, and no dead reckoning tells it apart from the walker's position. The
ideal filter here *knows* the walk's shape exactly (perfect dead reckoning:
only a constant offset is unknown) and the exact error model the fixes were
drawn with (Gauss-Markov ``sigma_c`` over ``tau_s`` plus white ``sigma_w``,
per axis): the least-squares best any causal filter can expect. On one
realisation a filter with another model can beat it by luck, so it is not a
hard floor; but a goal below it asks a real filter to beat the ideal one on
that walk, and the gap between a fused result and it is what the real filter
(its dead reckoning, its noise model) costs.

Per axis the state is ``[offset, u]``: ``offset`` constant (diffuse prior), ``u``
a unit-variance Gauss-Markov process; a fix measures ``offset + sigma_c u + white``
(the bias scales at once when the condition changes, as the simulator draws it). That
scaling is the simulator's, and no receiver tells its user of it: with it, two conditions'
fixes give the offset away. ``blind=True`` takes the slow error after a change of condition
for a new, independent one, what a real filter can assume; the campaign's accuracy columns
use it, the consistency column the exact model.

The ideal smoother is the same model over the whole recording, both sides of
an outage: with perfect dead reckoning the track's only error is the offset,
one number per axis for the whole walk, and its fixed-interval estimate is
the filter's estimate after the last fix (:func:`ideal_smoothed_error`). A
smoother's error anywhere cannot be expected below it: it is what the GNSS's
slow error leaves after every fix of the recording has been averaged.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .evaluate import load, ned_errors


def perfect_dr_errors(err_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                      use: np.ndarray | None = None, sigma_out: np.ndarray | None = None,
                      blind: bool = False) -> np.ndarray:
    """Position error of the ideal filter after each fix, one axis.

    ``err_m``: the GNSS error of each fix (m), ``t_s`` its time; ``tau_s``, ``sigma_c_m``,
    ``sigma_w_m`` scalars or per-fix arrays (the model in force at that fix); ``use``: fixes
    the ideal filter may fuse (False: known blunders, which it skips); ``sigma_out``, when
    given (length of ``err_m``), receives the filter's own sigma of that error.

    ``blind``: the filter does not know that a new condition scales the same slow error (the
    simulator's model); at each change of ``sigma_c_m`` it takes the slow error for a new,
    independent one, as a real receiver's user must. Knowing the scaling, two conditions
    measure two combinations of offset and slow error, and the filter reads the offset from
    a few fixes after the change: the exact model's privilege, no real filter's.
    """
    n = len(err_m)
    tau = np.broadcast_to(np.asarray(tau_s, float), (n,))
    sc = np.broadcast_to(np.asarray(sigma_c_m, float), (n,))
    sw = np.broadcast_to(np.asarray(sigma_w_m, float), (n,))
    use = np.ones(n, bool) if use is None else use
    # the bias is sigma_c times a unit-variance Gauss-Markov state (as the simulator draws it), so
    # a change of condition scales it at once: x = [offset, unit state]
    x = np.zeros(2)
    P = np.diag([1e6, 1.0])
    out = np.empty(n)
    t_prev = t_s[0] if n else 0.0
    for k in range(n):
        a = math.exp(-max(t_s[k] - t_prev, 0.0) / tau[k])
        t_prev = t_s[k]
        x[1] *= a
        P[0, 1] *= a
        P[1, 0] *= a
        P[1, 1] = a * a * P[1, 1] + (1.0 - a * a)
        if blind and k and sc[k] != sc[k - 1]:
            x[1] = 0.0
            P[0, 1] = P[1, 0] = 0.0
            P[1, 1] = 1.0
        if use[k]:
            h = np.array([1.0, sc[k]])
            s = float(h @ P @ h) + max(sw[k], 1e-3) ** 2
            K = P @ h / s
            x = x + K * (err_m[k] - h @ x)
            P = P - np.outer(K, h @ P)
        out[k] = x[0]
        if sigma_out is not None:
            sigma_out[k] = math.sqrt(max(P[0, 0], 0.0))
    return out


def horizontal_errors(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                      use: np.ndarray | None = None, blind: bool = False) -> np.ndarray:
    """Horizontal error of the ideal filter after each fix (north and east run apart)."""
    en = perfect_dr_errors(err_ne_m[:, 0], t_s, tau_s, sigma_c_m, sigma_w_m, use, blind=blind)
    ee = perfect_dr_errors(err_ne_m[:, 1], t_s, tau_s, sigma_c_m, sigma_w_m, use, blind=blind)
    return np.hypot(en, ee)


def ideal_rms(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
              use: np.ndarray | None = None, score: np.ndarray | None = None, blind: bool = False) -> float:
    """Horizontal RMS error of the ideal filter, over ``score`` fixes."""
    eh = horizontal_errors(err_ne_m, t_s, tau_s, sigma_c_m, sigma_w_m, use, blind)
    score = np.ones(len(t_s), bool) if score is None else score
    return float(np.sqrt(np.mean(eh[score] ** 2)))


def ideal_in_2sigma(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                    use: np.ndarray | None = None, score: np.ndarray | None = None, blind: bool = False) -> float:
    """Fraction of (fix, axis) where the ideal filter's error is within twice its own sigma.

    The ideal filter is consistent by construction (its model is the truth's), so over many
    walks this is 0.954; on one walk it is what that walk's realisation allows a consistent
    filter: a slow error that sits near 2 sigma for the whole walk leaves it far below.
    """
    score = np.ones(len(t_s), bool) if score is None else score
    inside = []
    for axis in range(2):
        sd = np.empty(len(t_s))
        e = perfect_dr_errors(err_ne_m[:, axis], t_s, tau_s, sigma_c_m, sigma_w_m, use, sigma_out=sd, blind=blind)
        inside.append(np.abs(e[score]) <= 2.0 * sd[score])
    return float(np.mean(np.concatenate(inside)))


def error_before(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                 use: np.ndarray | None = None, t_end_s: float = math.inf, blind: bool = False) -> float | None:
    """Horizontal error of the ideal filter at its last fix before ``t_end_s``: with perfect dead
    reckoning its error at an outage's end too, the GNSS error it carries into the outage."""
    before = np.flatnonzero(t_s < t_end_s)
    if not len(before):
        return None
    # the filter is causal: its error at the last fix before t_end_s owes nothing to later fixes
    return float(horizontal_errors(err_ne_m, t_s, tau_s, sigma_c_m, sigma_w_m, use, blind)[before[-1]])


def max_in_windows(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                   use: np.ndarray | None = None, windows_s=(), blind: bool = False) -> float | None:
    """Largest horizontal error of the ideal filter at the fixes inside ``windows_s`` ((start,
    end) pairs, s); None when no fix falls inside one. The ideal filter skips the fixes ``use``
    marks False (it knows the blunders), so inside a blunder window this is the error it would
    have there anyway: what "blunders max" can be on that walk."""
    inside = np.zeros(len(t_s), bool)
    for a, b in windows_s:
        inside |= (t_s >= a) & (t_s <= b)
    if not inside.any():
        return None
    return float(horizontal_errors(err_ne_m, t_s, tau_s, sigma_c_m, sigma_w_m, use, blind)[inside].max())


def ideal_smoothed_error(err_ne_m: np.ndarray, t_s: np.ndarray, tau_s, sigma_c_m, sigma_w_m,
                         use: np.ndarray | None = None) -> float | None:
    """Horizontal error of the ideal fixed-interval smoother, the same at every instant of the
    walk: the filter's after the last fix."""
    return error_before(err_ne_m, t_s, tau_s, sigma_c_m, sigma_w_m, use)


def gps_error_model(batch: Path, variant: dict) -> tuple | None:
    """This walk's GPS error and the simulator's model of it at each fix: ``(err_ne, t_s, tau_s,
    sigma_m, use)`` (Gauss-Markov of the condition in force, no white part; ``use`` False on
    blunders), or None with fewer than two fixes."""
    from simulator.scenario import DEGRADED_DEFAULT, GOOD_DEFAULT

    tracks = load(batch)
    gps, truth = tracks.gps, tracks.truth
    if len(gps) < 2:
        return None
    en, ee, _ = ned_errors(gps, truth)
    idx = np.clip(np.searchsorted(truth[:, 0], gps[:, 0]), 0, len(truth) - 1)
    good, blunder = truth[idx, 5] > 0.5, truth[idx, 6] > 0.5
    model = variant.get("gps", {})
    g = {"sigma_h_m": GOOD_DEFAULT.sigma_h_m, "tau_s": GOOD_DEFAULT.tau_s, **model.get("good", {})}
    d = {"sigma_h_m": DEGRADED_DEFAULT.sigma_h_m, "tau_s": DEGRADED_DEFAULT.tau_s, **model.get("degraded", {})}
    tau = np.where(good, g["tau_s"], d["tau_s"])
    sig = np.where(good, g["sigma_h_m"], d["sigma_h_m"])
    return np.column_stack([en, ee]), gps[:, 0] * 1e-9, tau, sig, ~blunder


def on_walk(fn, batch: Path, variant: dict, **kw):
    """``fn(err_ne, t_s, tau, sigma_c, 0.01, use=..., **kw)``, one of the functions above, on this
    walk's GPS error and model (:func:`gps_error_model`); None with fewer than two fixes."""
    m = gps_error_model(batch, variant)
    if m is None:
        return None
    err, t_s, tau, sig, use = m
    return fn(err, t_s, tau, sig, 0.01, use=use, **kw)


def ideal_gps_rms(batch: Path, variant: dict, score_from_ns: float | None = None, blind: bool = False) -> float | None:
    """Horizontal RMS of the ideal filter on this walk, scored on the fixes from ``score_from_ns``
    (``blind``: to the scaling of the slow error at a change of condition, :func:`perfect_dr_errors`)."""
    m = gps_error_model(batch, variant)
    if m is None:
        return None
    err, t_s, tau, sig, use = m
    score = None if score_from_ns is None else t_s >= score_from_ns * 1e-9
    return ideal_rms(err, t_s, tau, sig, 0.01, use=use, score=score, blind=blind)


def ideal_smoothed_m(batch: Path, variant: dict) -> float | None:
    """The ideal smoother's horizontal error on this walk."""
    return on_walk(ideal_smoothed_error, batch, variant)


def ideal_gps_in_2sigma(batch: Path, variant: dict) -> float | None:
    """The ideal filter's own consistency on this walk (:func:`ideal_in_2sigma`)."""
    return on_walk(ideal_in_2sigma, batch, variant)


def ideal_error_before(batch: Path, variant: dict, t_ns: float, blind: bool = False) -> float | None:
    """The ideal filter's horizontal error at its last fix before ``t_ns`` (an outage's start)."""
    return on_walk(error_before, batch, variant, t_end_s=t_ns * 1e-9, blind=blind)


def ideal_blunder_max(batch: Path, variant: dict, blind: bool = False) -> float | None:
    """The ideal filter's largest error inside this walk's blunder windows, scored as the
    accuracy benchmark scores the fused track there (to ``BLUNDER_AFTER_NS`` after each)."""
    import json

    from bus_schema.mcap import read_metadata

    from .accuracy import BLUNDER_AFTER_NS

    blunders = json.loads(read_metadata(batch).get("scenario", [{}])[0].get("blunders", "[]"))
    if not blunders:
        return None
    windows = [(b["start_ns"] * 1e-9, (b["end_ns"] + BLUNDER_AFTER_NS) * 1e-9) for b in blunders]
    return on_walk(max_in_windows, batch, variant, windows_s=windows, blind=blind)
