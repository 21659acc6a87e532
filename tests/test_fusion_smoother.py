"""The fixed-interval smoother: its backward pass against a textbook RTS smoother, and `fusion smooth`
on a recording with two units."""

import json
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from bus_schema import codec, keys
from bus_schema.mcap import iter_records
from bus_schema.messages import NavState, Truth
from services.fusion.smoother import SmootherLog, smooth
from support import PYTHON, team_recording

pytestmark = pytest.mark.timeout(300)


def _simulate_cv(rng, n=200, dt=0.1, gap=(80, 150)):
    """A constant-velocity walker, position fixes (sigma 1 m) except inside ``gap``."""
    x = np.zeros((n, 2))
    x[0] = (0.0, 1.2)
    for k in range(1, n):
        x[k] = (x[k - 1, 0] + dt * x[k - 1, 1], x[k - 1, 1] + rng.normal(0, 0.05))
    z = x[:, 0] + rng.normal(0, 1.0, n)
    has = np.ones(n, bool)
    has[gap[0]:gap[1]] = False
    return x, z, has


def test_backward_pass_equals_a_textbook_rts_smoother():
    """The closed-loop error-state log (P before each propagate, Phi, q, fed-back dx) gives the
    same smoothed states as the state-space RTS smoother on the same data."""
    rng = np.random.default_rng(7)
    dt, q_v, r = 0.1, 0.05 ** 2, 1.0
    x_true, z, has = _simulate_cv(rng)
    Phi = np.array([[1.0, dt], [0.0, 1.0]])
    Q = np.diag([0.0, q_v])
    H = np.array([[1.0, 0.0]])
    # textbook forward filter and RTS
    xf, Pf, xp, Pp = [], [], [], []
    x, P = np.array([0.0, 1.0]), np.diag([4.0, 1.0])
    for k in range(len(z)):
        if k:
            x, P = Phi @ x, Phi @ P @ Phi.T + Q
        xp.append(x.copy()); Pp.append(P.copy())
        if has[k]:
            S_ = H @ P @ H.T + r
            K = P @ H.T / S_
            x = x + (K * (z[k] - H @ x)).ravel()
            P = (np.eye(2) - K @ H) @ P
        xf.append(x.copy()); Pf.append(P.copy())
    xs = [xf[-1]]
    Ps = [Pf[-1]]
    for k in range(len(z) - 2, -1, -1):
        C = Pf[k] @ Phi.T @ np.linalg.inv(Pp[k + 1])
        xs.insert(0, xf[k] + C @ (xs[0] - xp[k + 1]))
        Ps.insert(0, Pf[k] + C @ (Ps[0] - Pp[k + 1]) @ C.T)
    # the same filter closed loop: nominal state, error estimate fed back after every update
    log = SmootherLog(n=2)
    nominal, P = np.array([0.0, 1.0]), np.diag([4.0, 1.0])
    noms = []
    for k in range(len(z)):
        if k:
            log.propagate(k, P, Phi, np.diag(Q))
            nominal, P = Phi @ nominal, Phi @ P @ Phi.T + Q
        else:
            log.propagate(0, P, np.eye(2), np.zeros(2))
        if has[k]:
            innov = H @ nominal - z[k]                 # prediction minus observation
            S_ = H @ P @ H.T + r
            K = P @ H.T / S_
            dx = (K * innov).ravel()                   # estimate minus truth
            P = (np.eye(2) - K @ H) @ P
            nominal = nominal - dx
            log.feedback(dx)
        noms.append(nominal.copy())
    s, var = smooth(log, P)
    smoothed = np.array(noms) - s
    assert np.allclose(smoothed, np.array(xs), atol=1e-4), np.abs(smoothed - np.array(xs)).max()
    assert np.allclose(var, np.array([np.diag(p) for p in Ps]), rtol=1e-3, atol=1e-6)
    # and it is what a smoother is for: inside the gap far better than the forward filter
    gap = slice(80, 150)
    fwd_err = np.abs(np.array(xf)[gap, 0] - x_true[gap, 0])
    sm_err = np.abs(smoothed[gap, 0] - x_true[gap, 0])
    assert sm_err.max() < 0.6 * fwd_err.max()


def test_a_reinitialised_state_forgets_its_past_and_the_others_do_not():
    """ErrorStateEKF.reset_block is logged as a step that forgets only the states it resets: a later
    fix of state 0 reaches back across it, one of state 1 (re-initialised) does not."""
    from services.fusion.ekf import ErrorStateEKF

    noise = dict(accel_psd_m2ps3=0.0, gyro_psd_rad2ps=0.0, ba_psd_m2ps5=0.0, bg_psd_rad2ps3=0.0, tau_ba_s=1e9, tau_bg_s=1e9, step_psd_m2ps=0.0,
                 tau_gps_s=1e9)
    ekf = ErrorStateEKF(np.full(20, 1.0), noise)
    ekf.gps_sigma = np.zeros(3)
    log = SmootherLog()
    ekf.log = log
    for k in range(3):
        ekf.propagate(0.1, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t_ns=k)
    ekf.reset_block([1], 4.0)
    ekf.propagate(0.1, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), t_ns=3)
    H = np.zeros((2, 20))
    H[0, 0] = H[1, 1] = 1.0
    ekf.correct(np.array([0.8, 0.8]), H, np.eye(2) * 0.01, None)
    s, var = smooth(log, ekf.P)
    before = 1          # a step before the reset
    assert s[-1, 0] == 0.0 and s[before, 0] > 0.5          # the fix of state 0 reaches back ...
    assert abs(s[before, 1]) < 0.02     # ... the one of the re-initialised state does not (only via velocity)
    assert var[before, 1] == pytest.approx(1.0, rel=0.05) and var[before, 0] < 0.05


@pytest.fixture(scope="module")
def two_units(tmp_path_factory):
    return team_recording(tmp_path_factory.mktemp("smooth") / "team.mcap", ("alpha", "bravo"), first_seed=5,
                          duration_s=60.0)


def test_fusion_smooth_writes_every_unit(two_units, tmp_path):
    out = tmp_path / "smoothed.mcap"
    # a team recording carries no scenario metadata: the declination is given, as in the field
    scenario = json.loads((Path(__file__).parents[1] / "simulator" / "scenarios" / "demo.json").read_text())
    run = subprocess.run([PYTHON, "-m", "services.fusion", "smooth", str(two_units), "-o", str(out),
                          "--declination-deg", str(scenario["magnetic"]["declination_deg"])],
                         capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stderr
    assert run.stdout.count("fusion smooth:") == 2
    navs: dict = {}
    for rec in iter_records(out):
        key = keys.parse(rec.topic)
        if key.kind == "nav":
            m = codec.decode(NavState, rec.data)
            navs.setdefault((key.unit, key.name), []).append(m)
    truths: dict = {}
    for rec in iter_records(two_units):
        key = keys.parse(rec.topic)
        if key.kind == "truth":
            m = codec.decode(Truth, rec.data)
            truths.setdefault(key.unit, {})[m.t_ns] = m.yaw_deg
    for unit in ("alpha", "bravo"):
        fused, smoothed = navs[(unit, "fused")], navs[(unit, "smoothed")]
        assert len(smoothed) > 500 and all(m.source == "smoothed" and m.unit == unit for m in smoothed)
        # smoothing moves the track, a little, and never leaves it
        f = {m.t_ns: m for m in fused}
        d = [math.hypot((m.lat_deg - f[m.t_ns].lat_deg) * 111e3, (m.lon_deg - f[m.t_ns].lon_deg) * 68e3)
             for m in smoothed if m.t_ns in f and f[m.t_ns].lat_deg is not None]
        assert d and max(d) < 10.0 and max(d) > 0.0
        # the smoothed attitude is the filter's with the smoothed error removed: closer to the truth
        truth = truths[unit]
        tt = np.array(sorted(truth))
        true_yaw = np.unwrap(np.radians([truth[t] for t in tt]))

        def yaw_rms_deg(track):
            t = np.array([m.t_ns for m in track if m.yaw_deg is not None and m.mode != "initializing"])
            y = np.radians([m.yaw_deg for m in track if m.yaw_deg is not None and m.mode != "initializing"])
            err = (y - np.interp(t, tt, true_yaw) + math.pi) % (2 * math.pi) - math.pi
            return math.degrees(float(np.sqrt(np.mean(err ** 2))))

        assert yaw_rms_deg(smoothed) < 0.9 * yaw_rms_deg(fused)


def test_fusion_smooth_bad_input_is_one_line(tmp_path):
    run = subprocess.run([PYTHON, "-m", "services.fusion", "smooth", str(tmp_path / "none.mcap"), "-o",
                          str(tmp_path / "o.mcap")], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and len(run.stderr.strip().splitlines()) == 1 and "no such file" in run.stderr


def test_gpx_and_plot_carry_the_smoothed_track(two_units, tmp_path):
    from test_gpx_exporter import gpx_valid, tracks_of
    out = tmp_path / "smoothed.mcap"
    subprocess.run([PYTHON, "-m", "services.fusion", "smooth", str(two_units), "-o", str(out)],
                   capture_output=True, text=True, timeout=240, check=True)
    gpx, png = tmp_path / "bravo.gpx", tmp_path / "bravo.png"
    run = subprocess.run([PYTHON, "-m", "services.gpx_exporter", str(out), "-o", str(gpx), "--unit", "bravo",
                          "--plot", str(png)], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    ok, why = gpx_valid(gpx)
    assert ok, why
    tracks = tracks_of(gpx)
    assert sum(tracks["smoothed"]) > 500 and sum(tracks["fused"]) > 500
    assert png.stat().st_size > 10_000


def _nav_outputs(path) -> dict:
    out: dict = {}
    for rec in iter_records(path):
        out.setdefault(rec.topic, []).append(rec.data)
    return out


def test_the_team_smoothed_from_each_cims_own_recording_in_segments(two_units, tmp_path):
    """After a mission the station is given each CIM's recording: bravo's in three segments (a
    recorder rotating its file), with alpha's nav that crossed the radio into it. Read as one, given
    in any order, they smooth to exactly what the one team file smooths to."""
    from bus_schema.mcap import BusMcapWriter

    scenario = json.loads((Path(__file__).parents[1] / "simulator" / "scenarios" / "demo.json").read_text())
    dec = str(scenario["magnetic"]["declination_deg"])
    (alpha,) = (two_units.parent / f"{two_units.stem}-alpha").glob("*.mcap")
    (bravo,) = (two_units.parent / f"{two_units.stem}-bravo").glob("*.mcap")
    records = list(iter_records(bravo))
    times = sorted({r.log_time_ns for r in records})
    cuts = [times[0], times[len(times) // 3], times[2 * len(times) // 3], times[-1] + 1]
    crossed = [r for r in iter_records(alpha) if "/nav/" in r.topic or "/sensor/gps" in r.topic][::10]
    segments = []
    for i in range(3):
        segments.append(tmp_path / f"bravo-{i:03d}.mcap")
        with BusMcapWriter(segments[-1]) as writer:
            for r in records + (crossed if i == 1 else []):
                if cuts[i] <= r.log_time_ns < cuts[i + 1]:
                    writer.write_bytes(r.topic, r.data, log_time_ns=r.log_time_ns, sequence=r.sequence,
                                       publish_time_ns=r.publish_time_ns, type_name=r.type_name)
    whole, parts = tmp_path / "whole.mcap", tmp_path / "parts.mcap"
    for inputs, out in (([two_units], whole), ([segments[2], alpha, segments[0], segments[1]], parts)):
        run = subprocess.run([PYTHON, "-m", "services.fusion", "smooth", *map(str, inputs), "-o", str(out),
                              "--declination-deg", dec], capture_output=True, text=True, timeout=240)
        assert run.returncode == 0, run.stderr
        assert run.stdout.count("fusion smooth:") == 2, run.stdout
    expected, got = _nav_outputs(whole), _nav_outputs(parts)
    assert {keys.parse(t).unit for t in expected} == {"alpha", "bravo"}
    assert len(expected["d2s2/bravo/nav/smoothed"]) > 500
    assert got == expected
