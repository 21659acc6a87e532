"""What "true error inside 2 sigma" a consistent filter shows on one walk, when the GNSS error is slow.

The campaign scores consistency per walk: the share of a walk's epochs whose error is within
2 sigma on each horizontal axis, and its goal is that share's worst decile over the walks
(``in 2-sigma p10 >= 0.9``). A consistent filter's share is 0.95 *on average* over many walks.
On one walk, though, a GNSS error correlated over 20-120 s is a few independent draws, and so
is the part of it the filter cannot tell from its own position: one walk's error may sit near
2 sigma for a minute. The share then scatters from walk to walk, and its worst decile is lower
than the average by how much, this measures.

The filter here is consistent by construction: a two-state Kalman filter per axis (position,
a random walk of ``q`` m^2/s: dead reckoning's drift between fixes; GNSS slow error, Gauss-Markov
``sigma_c`` over ``tau``) plus white noise ``sigma_w``, whose model *is* the truth's. Each walk
draws its receiver as the campaign does (sigma scaled 0.7-1.4, correlation time 20-120 s, 1-10
Hz; 85 % of the variance slow) and is scored from 25 s on, 200 s long, like test1 and test2.
``q = 0`` is perfect dead reckoning (the ideal filter's); with the campaign's 0.1-0.5 m/s of
Doppler velocity noise, a chest unit's drift between fixes is of the order of 0.01-0.3 m^2/s,
and the table spans that. In the test1-like case half the fixes are lost, in runs of seconds
(the multipath blunders, which the gate refuses). Also printed: the factor on sigma that a
consistent filter would need for a worst decile of 0.9.

    python -m bench.consistency [--walks 2000] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from .accuracy import OUT

RATES_HZ = (1.0, 2.0, 4.0, 5.0, 10.0)
SLOW_SHARE = 0.85


def simulate(q_m2ps: float, *, walks: int, rng: np.random.Generator, sigma_m: float = 3.0,
             blunders: bool = False, duration_s: float = 200.0, score_from_s: float = 25.0):
    """The filter's errors and sigmas from ``score_from_s`` on: a list of ``(err_m, sigma_m)`` pairs, one per
    rate group, each (2 x walks, epochs): the group's walks' north axes, then their east axes."""
    out = []
    rate = rng.choice(RATES_HZ, walks)
    for hz in RATES_HZ:
        n = int(np.sum(rate == hz))
        if not n:
            continue
        dt = 1.0 / hz
        # one receiver per walk, the same on both axes: rows [0, n) north, [n, 2n) east
        sig = np.tile(sigma_m * rng.uniform(0.7, 1.4, n), 2)
        tau = np.tile(rng.uniform(20.0, 120.0, n), 2)
        n *= 2
        sc, sw = sig * math.sqrt(SLOW_SHARE), sig * math.sqrt(1.0 - SLOW_SHARE)
        a = np.exp(-dt / tau)
        # truth: position drift p (the estimate's reference moves by q) and the slow error b
        p = np.zeros(n)
        b = rng.normal(0.0, 1.0, n) * sc
        # the filter starts at the first fix: position = fix, its error shared with the slow error
        z0 = p + b + rng.normal(0.0, 1.0, n) * sw
        xp, xb = z0.copy(), np.zeros(n)
        P00, P01, P11 = sig ** 2, -sc ** 2, sc ** 2
        lost = np.zeros(n, bool)
        errs, sigs = [], []
        for k in range(1, int(duration_s * hz)):
            # truth
            p = p + rng.normal(0.0, 1.0, n) * math.sqrt(q_m2ps * dt)
            b = a * b + rng.normal(0.0, 1.0, n) * sc * np.sqrt(1.0 - a * a)
            # prediction (the position estimate stays; the slow error's estimate decays)
            xb = a * xb
            P00 = P00 + q_m2ps * dt
            P01 = a * P01
            P11 = a * a * P11 + sc ** 2 * (1.0 - a * a)
            if blunders:
                # runs of lost fixes, the same on both axes: about half the time, in runs of a few seconds
                flip = np.tile(rng.random(n // 2) < dt / 6.0, 2)
                lost = np.where(flip, ~lost, lost)
            use = ~lost
            z = p + b + rng.normal(0.0, 1.0, n) * sw
            S = P00 + 2.0 * P01 + P11 + sw ** 2
            k0, k1 = (P00 + P01) / S, (P01 + P11) / S
            innov = z - (xp + xb)
            xp = np.where(use, xp + k0 * innov, xp)
            xb = np.where(use, xb + k1 * innov, xb)
            n00 = P00 - k0 * (P00 + P01)
            n01 = P01 - k0 * (P01 + P11)
            n11 = P11 - k1 * (P01 + P11)
            P00, P01, P11 = np.where(use, n00, P00), np.where(use, n01, P01), np.where(use, n11, P11)
            if k * dt >= score_from_s:
                errs.append(xp - p)
                sigs.append(np.sqrt(P00))
        out.append((np.array(errs).T, np.array(sigs).T))
    return out


def shares(groups, factor: float = 1.0) -> np.ndarray:
    """Each walk's share of epochs (both axes) with the error inside ``2 x factor`` sigma, as the campaign scores it."""
    out = []
    for e, s in groups:
        inside = np.abs(e) <= 2.0 * factor * s
        half = len(inside) // 2
        out.append(0.5 * (inside[:half].mean(axis=1) + inside[half:].mean(axis=1)))
    return np.concatenate(out)


def nees_rms(groups) -> float:
    return float(np.sqrt(np.mean(np.concatenate([((e / s) ** 2).ravel() for e, s in groups]))))


def factor_for(groups, p10: float = 0.9) -> float:
    """The smallest factor on sigma whose worst decile of walks reaches ``p10``."""
    lo, hi = 1.0, 3.0
    if np.percentile(shares(groups, lo), 10) >= p10:
        return lo
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if np.percentile(shares(groups, mid), 10) >= p10 else (mid, hi)
    return hi


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--walks", type=int, default=2000, help="walks per case")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    print("| case | dead reckoning q, m^2/s | NEES RMS | in 2-sigma mean | in 2-sigma p10 | sigma factor for p10 0.9 |")
    print("|---|---|---|---|---|---|")
    rows = []
    for name, sigma, blunders in (("test2-like (3 m, every fix)", 3.0, False), ("test1-like (6 m, half the fixes lost)", 6.0, True)):
        for q in (0.0, 0.01, 0.03, 0.1, 0.3):
            groups = simulate(q, walks=args.walks, rng=np.random.default_rng(args.seed), sigma_m=sigma, blunders=blunders)
            s = shares(groups)
            row = {"case": name, "q_m2ps": q, "nees_rms": nees_rms(groups), "in_2sigma_mean": float(s.mean()),
                   "in_2sigma_p10": float(np.percentile(s, 10)), "sigma_factor_for_p10_0_9": factor_for(groups)}
            rows.append(row)
            print(f"| {name} | {q:g} | {row['nees_rms']:.2f} | {row['in_2sigma_mean']:.3f} | {row['in_2sigma_p10']:.3f} "
                  f"| {row['sigma_factor_for_p10_0_9']:.2f} |")
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "consistency.json").write_text(json.dumps({"walks": args.walks, "seed": args.seed, "rows": rows}, indent=1))
    print(f"wrote {OUT / 'consistency.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
