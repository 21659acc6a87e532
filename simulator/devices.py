"""Device error models and the byte streams of the three devices (pure numpy, seeded).

:func:`simulate` turns a scenario and a seed into what the devices send:

- IMU (SparkFun 6DOF v4): samples on the board's own oscillator
  (``rate_hz * (1 + clock_ppm 1e-6)``), ideal specific force / rate from the
  truth, then scale factor, axis misalignment, turn-on bias, bias drift with
  temperature, white noise, 10-bit quantization through
  :class:`~devices.sparkfun_6dof.Calibration`, the uint16 counter
  (wraps at 65536) and optional dropped frames;
- compass (OS5000): magnetic heading from the (indoors disturbed) field with
  tilt from a 1 s average of the specific force (what a compass that levels
  itself with its own accelerometer sees on a walking chest), noise;
- GPS: 1 Hz epochs, first-order Gauss-Markov position error, multipath
  blunders in degraded windows, no fix when absent, Doppler speed/course with
  noise, HDOP / satellites / GST consistent with the condition.

Every figure and its source is in docs/simulator.md. Each device has its own
random stream derived from the seed, so changing one model leaves the others'
numbers alone.

Times: ``t_s`` is scenario time (0 = ``scenario.start_ns`` on the CIM clock);
``t_rx_s`` is when the last byte of the frame reaches the host.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

import geodesy
from devices.constants import BITS_PER_BYTE, STANDARD_GRAVITY_MPS2
from devices.sparkfun_6dof import CHANNELS, Calibration, frame_bytes_max

from . import emitters
from .scenario import Scenario
from .truth import Trajectory

T_CAL_C = 20.0      # temperature at which the calibration file was made


# --------------------------------------------------------------------------- figures (docs/simulator.md)
@dataclass(frozen=True)
class ImuErrorFigures:
    """One-sigma figures of the IMU error model (per axis)."""

    accel_noise_mps2: float = 0.0045 * STANDARD_GRAVITY_MPS2       # 350 ug/rtHz over ~160 Hz
    accel_bias_mps2: float = 0.08                                 # residual after the zero-level calibration
    accel_bias_tc_mps2_per_c: float = 0.001 * STANDARD_GRAVITY_MPS2  # ~1 mg/degC zero-g drift
    accel_scale: float = 0.01
    accel_misalign_rad: float = 0.005
    gyro_noise_radps: float = math.radians(0.014 * math.sqrt(140.0))  # 0.014 dps/rtHz over 140 Hz
    gyro_bias_radps: float = math.radians(0.5)
    gyro_bias_tc_radps_per_c: float = math.radians(0.05)
    gyro_scale: float = 0.01
    gyro_misalign_rad: float = 0.005
    accel_bias_gm_mps2: float = 0.002 * STANDARD_GRAVITY_MPS2      # in-run bias instability
    gyro_bias_gm_radps: float = math.radians(0.05)
    bias_gm_tau_s: float = 120.0
    mag_noise_ut: float = 0.3
    mag_hard_iron_ut: float = 1.0
    sample_latency_s: float = 0.0003   # ADC conversion + firmware before the first byte
    host_latency_s: float = 0.0002     # mean of the exponential USB-serial / pty delay


@dataclass
class ImuStream:
    """IMU frames. Arrays have one row per *sampled* frame; ``sent`` marks the ones transmitted."""

    t_s: np.ndarray           # (N,) sampling instants
    t_rx_s: np.ndarray        # (N,) last byte at the host
    count: np.ndarray         # (N,) uint16 counter as sent
    counts: np.ndarray        # (N, 9) ADC counts of all nine channels, frame order
    sent: np.ndarray          # (N,) bool, False for a dropped frame
    temp_c: np.ndarray        # (N,) board temperature (not transmitted by the 6DOF v4)
    f_b: np.ndarray           # (N, 3) specific force before quantization (with errors)
    omega_ib_b: np.ndarray    # (N, 3) rate before quantization (with errors)
    calibration: Calibration
    active_idx: np.ndarray    # indices into CHANNELS of the active channels
    frame_bytes: int
    format: str
    errors: dict = field(default_factory=dict)

    def frames(self) -> list[bytes]:
        """The bytes of every transmitted frame, in order."""
        idx = np.flatnonzero(self.sent)
        counts = self.counts[idx][:, self.active_idx]
        if self.format == "binary":
            rows = emitters.imu_binary_frames(self.count[idx], counts)
            return [bytes(r) for r in rows]
        return emitters.imu_ascii_frames(self.count[idx], counts)


@dataclass
class CompassStream:
    t_s: np.ndarray
    t_rx_s: np.ndarray
    sentences: list[bytes]
    heading_deg: np.ndarray   # as sent (0.1 deg resolution)
    pitch_deg: np.ndarray
    roll_deg: np.ndarray
    temp_c: np.ndarray
    mag_mg: np.ndarray        # (N, 3) forward-left-up, as sent
    accel_g: np.ndarray       # (N, 3) forward-left-up, as sent
    disturbed: np.ndarray     # (N,) bool


@dataclass
class GpsEpoch:
    t_s: float                 # fix time (scenario time, whole UTC second)
    t_utc_ns: int
    sentences: list[bytes]
    t_rx_s: list[float]        # last byte of each sentence
    condition: str
    blunder: bool
    error_ned_m: np.ndarray    # injected position error (3,)
    fix: dict | None           # values put into the sentences (None: no fix)


@dataclass
class Blunder:
    start_s: float
    end_s: float
    offset_ne_m: tuple[float, float]


@dataclass
class Simulation:
    scenario: Scenario
    seed: int
    duration_s: float
    trajectory: Trajectory
    imu: ImuStream
    compass: CompassStream
    gps: list[GpsEpoch]
    blunders: list[Blunder]


def _tx_s(nbytes, baud: int):
    return np.asarray(nbytes) * BITS_PER_BYTE / float(baud)


def temperature_c(scenario: Scenario, t_s) -> np.ndarray:
    """Board temperature: first-order warm-up from ``start_c`` to ``end_c``."""
    tp = scenario.temperature
    return tp.end_c + (tp.start_c - tp.end_c) * np.exp(-np.asarray(t_s, float) / tp.tau_s)


def earth_field_n(scenario: Scenario) -> np.ndarray:
    """Undisturbed geomagnetic field in NED, uT, shape (3,)."""
    m = scenario.magnetic
    inc, dec = math.radians(m.inclination_deg), math.radians(m.declination_deg)
    return m.field_ut * np.array([math.cos(inc) * math.cos(dec), math.cos(inc) * math.sin(dec), math.sin(inc)])


def disturbance_n(scenario: Scenario, t_s: np.ndarray, dist_m: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indoor magnetic disturbance field (uT, (M, 3)) and a flag per time (inside a window).

    Steel in floors, walls and furniture: a field that changes with where the
    walker is (a function of the distance walked, on the window's wavelength),
    ramped in and out over 1 s at the window edges.
    """
    t_s = np.asarray(t_s, float)
    out = np.zeros((t_s.size, 3))
    flag = np.zeros(t_s.size, bool)
    for i, w in enumerate(scenario.magnetic.disturbances):
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7, i]))
        p = rng.uniform(0, 2 * math.pi, 5)
        ramp = np.clip(np.minimum(t_s - w.start_s, w.end_s - t_s), 0.0, 1.0)
        k = 2 * math.pi / w.wavelength_m
        s = dist_m
        # horizontal part at most ~1.25 * strength: below the ~19 uT horizontal Earth field for the
        # shipped strengths, so the heading is off by tens of degrees, not turned around
        d = w.strength_ut * np.stack([
            0.4 * math.cos(p[3]) + 0.6 * np.sin(k * s + p[0]),
            0.4 * math.sin(p[3]) + 0.6 * np.cos(0.7 * k * s + p[1]),
            0.5 * np.sin(1.3 * k * s + p[2]),
        ], axis=-1)
        out += ramp[:, None] * d
        flag |= (t_s >= w.start_s) & (t_s < w.end_s)
    return out, flag


def _misalign(rng, scale_sigma: float, mis_sigma: float) -> np.ndarray:
    m = np.eye(3) + np.diag(rng.normal(0.0, scale_sigma, 3))
    off = rng.normal(0.0, mis_sigma, (3, 3))
    np.fill_diagonal(off, 0.0)
    return m + off


def counts_from_si(cal: Calibration, f_b: np.ndarray, omega_b: np.ndarray, mag_b: np.ndarray) -> np.ndarray:
    """:meth:`Calibration.counts_from_si`: body SI (N, 3) each -> (N, 9) counts in frame order."""
    return cal.counts_from_si(f_b, omega_b, mag_b)


class SiTables:
    """counts -> SI exactly as :class:`Calibration` computes it, by per-axis lookup.

    The calibration's axis matrices are signed permutations, so each body
    component is one sensor axis's value (times +-1, exact in floating point);
    a table of all 1024 counts per axis therefore reproduces the reader's
    ``accel_mps2`` / ``gyro_radps`` / ``mag_ut`` bit for bit.
    """

    def __init__(self, cal: Calibration):
        c = np.arange(1024)
        self.accel = np.array([cal.accel_mps2([v, v, v]) for v in c])   # (1024, 3) body
        self.gyro = np.array([cal.gyro_radps([v, v, v]) for v in c])
        self.mag = np.array([cal.mag_ut([v, v, v]) for v in c])
        self.acc_src = [int(np.flatnonzero(row)[0]) for row in cal.mat_bs_accel]
        self.gyr_src = [int(np.flatnonzero(row)[0]) for row in cal.mat_bs_gyro]

    def convert(self, counts9: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        mag_c, acc_c, gyr_c = counts9[:, 0:3], counts9[:, 3:6], counts9[:, 6:9]
        acc = np.stack([self.accel[acc_c[:, self.acc_src[i]], i] for i in range(3)], axis=-1)
        gyr = np.stack([self.gyro[gyr_c[:, self.gyr_src[i]], i] for i in range(3)], axis=-1)
        mag = np.stack([self.mag[mag_c[:, self.acc_src[i]], i] for i in range(3)], axis=-1)
        return acc, gyr, mag


def gauss_markov(rng, t_s: np.ndarray, sigma: float, tau_s: float, step_s: float = 1.0) -> np.ndarray:
    """A first-order Gauss-Markov process per axis (stationary, std ``sigma``) at times ``t_s``, (M, 3).

    Drawn on a ``step_s`` grid and interpolated linearly: the process is slow (tau >> step).
    """
    if t_s.size == 0:
        return np.zeros((0, 3))
    n = int(math.ceil(t_s[-1] / step_s)) + 2
    phi = math.exp(-step_s / tau_s)
    w = rng.normal(0.0, sigma * math.sqrt(1.0 - phi * phi), (n, 3))
    x = np.empty((n, 3))
    x[0] = rng.normal(0.0, sigma, 3)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + w[k]
    grid = np.arange(n) * step_s
    return np.stack([np.interp(t_s, grid, x[:, i]) for i in range(3)], axis=-1)


# --------------------------------------------------------------------------- IMU
def simulate_imu(sc: Scenario, traj: Trajectory, seed: int, duration_s: float,
                 figures: ImuErrorFigures = ImuErrorFigures()) -> ImuStream:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    imu = sc.imu
    cal = Calibration(accel_range_g=imu.accel_range_g, active=imu.active)
    rate = imu.rate_hz * (1.0 + imu.clock_ppm * 1e-6)
    n = int(math.floor(duration_s * rate)) + 1
    t = np.arange(n) / rate
    t = t[t <= duration_s]
    n = t.size
    st = traj.state(t)
    f_ideal, w_ideal = traj.ideal_imu(t, st)
    temp = temperature_c(sc, t)
    dtemp = (temp - T_CAL_C)[:, None]
    errors = {}
    if imu.errors:
        fig = figures
        m_a = _misalign(rng, fig.accel_scale, fig.accel_misalign_rad)
        m_g = _misalign(rng, fig.gyro_scale, fig.gyro_misalign_rad)
        b_a = rng.normal(0.0, fig.accel_bias_mps2, 3)
        b_g = rng.normal(0.0, fig.gyro_bias_radps, 3)
        tc_a = rng.normal(0.0, fig.accel_bias_tc_mps2_per_c, 3)
        tc_g = rng.normal(0.0, fig.gyro_bias_tc_radps_per_c, 3)
        hard = rng.normal(0.0, fig.mag_hard_iron_ut, 3)
        gm_a = gauss_markov(rng, t, fig.accel_bias_gm_mps2, fig.bias_gm_tau_s)
        gm_g = gauss_markov(rng, t, fig.gyro_bias_gm_radps, fig.bias_gm_tau_s)
        f_b = f_ideal @ m_a.T + b_a + tc_a * dtemp + gm_a + rng.normal(0.0, fig.accel_noise_mps2, (n, 3))
        w_b = w_ideal @ m_g.T + b_g + tc_g * dtemp + gm_g + rng.normal(0.0, fig.gyro_noise_radps, (n, 3))
        errors = {"accel_matrix": m_a.tolist(), "gyro_matrix": m_g.tolist(), "accel_bias_mps2": b_a.tolist(),
                  "gyro_bias_radps": b_g.tolist(), "accel_bias_tc_mps2_per_c": tc_a.tolist(),
                  "gyro_bias_tc_radps_per_c": tc_g.tolist(), "mag_hard_iron_ut": hard.tolist(),
                  "t_cal_c": T_CAL_C}
        mag_noise = rng.normal(0.0, fig.mag_noise_ut, (n, 3))
    else:
        f_b, w_b, hard, mag_noise = f_ideal, w_ideal, np.zeros(3), np.zeros((n, 3))
    b_n = earth_field_n(sc) + disturbance_n(sc, t, st.dist_m, seed)[0]
    mag_b = np.einsum("mji,mj->mi", st.C_nb, b_n) + hard + mag_noise
    counts = counts_from_si(cal, f_b, w_b, mag_b)
    count = (imu.counter_start + np.arange(n)) & 0xFFFF
    sent = rng.random(n) >= imu.drop_rate if imu.drop_rate > 0 else np.ones(n, bool)
    active_idx = np.array([CHANNELS.index(c) for c in cal.active])
    if imu.format == "binary":
        nbytes = np.full(n, frame_bytes_max("binary", len(active_idx)))
    else:
        nbytes = np.array([len(emitters.imu_ascii_frame(c, row)) for c, row in
                           zip(count.tolist(), counts[:, active_idx].tolist())])
    host = rng.exponential(figures.host_latency_s, n)
    t_rx = t + figures.sample_latency_s + _tx_s(nbytes, imu.baud) + host
    return ImuStream(t_s=t, t_rx_s=t_rx, count=count, counts=counts, sent=sent, temp_c=temp, f_b=f_b,
                     omega_ib_b=w_b, calibration=cal, active_idx=active_idx,
                     frame_bytes=int(nbytes[0]) if n else 0, format=imu.format, errors=errors)


# --------------------------------------------------------------------------- compass
def simulate_compass(sc: Scenario, traj: Trajectory, seed: int, duration_s: float) -> CompassStream:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    cs = sc.compass
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / cs.rate_hz)
    st = traj.state(t)
    # tilt from the specific force averaged over the last second (the compass levels with its accelerometer)
    offsets = np.linspace(-1.0, 0.0, 21)
    tt = np.clip(t[:, None] + offsets[None, :], 0.0, None).ravel()
    f_avg = traj.ideal_imu(tt)[0].reshape(t.size, offsets.size, 3).mean(axis=1)
    pitch_c = np.arctan2(f_avg[:, 0], np.hypot(f_avg[:, 1], f_avg[:, 2]))
    roll_c = np.arctan2(-f_avg[:, 1], -f_avg[:, 2])
    tilt_sigma = math.radians(cs.tilt_sigma_deg)
    pitch_c += rng.normal(0.0, tilt_sigma, t.size)
    roll_c += rng.normal(0.0, tilt_sigma, t.size)
    dist, disturbed = disturbance_n(sc, t, st.dist_m, seed)
    b_n = earth_field_n(sc) + dist
    b_b = np.einsum("mji,mj->mi", st.C_nb, b_n)
    # level the body field with the compass's own tilt: b_h = Ry(pitch) Rx(roll) b_b
    cr, sr, cp, sp = np.cos(roll_c), np.sin(roll_c), np.cos(pitch_c), np.sin(pitch_c)
    y1 = cr * b_b[:, 1] - sr * b_b[:, 2]
    z1 = sr * b_b[:, 1] + cr * b_b[:, 2]
    x2 = cp * b_b[:, 0] + sp * z1
    heading = np.degrees(np.arctan2(-y1, x2)) + rng.normal(0.0, cs.heading_sigma_deg, t.size)
    heading = np.mod(heading, 360.0)
    temp = temperature_c(sc, t) + 2.0  # the compass board runs a little warmer than ambient
    # OS5000 axes: forward, left, up (matches the thesis example's signs)
    flu = np.array([1.0, -1.0, -1.0])
    f_meas = traj.ideal_imu(t, st)[0] + rng.normal(0.0, 0.003 * STANDARD_GRAVITY_MPS2, (t.size, 3))
    accel_g = f_meas * flu / STANDARD_GRAVITY_MPS2
    mag_mg = (b_b + rng.normal(0.0, 0.1, (t.size, 3))) * flu * 10.0
    sentences = []
    hs, ps, rs, ts = [], [], [], []
    ms, acs = [], []
    for i in range(t.size):
        # "+ 0.0" turns a rounded -0.0 into 0.0: the compass does not print "-0.0"
        h = round(float(heading[i]), 1) % 360.0 + 0.0
        p = round(math.degrees(pitch_c[i]), 1) + 0.0
        r = round(math.degrees(roll_c[i]), 1) + 0.0
        tc = round(float(temp[i]), 1) + 0.0
        m = [round(float(v), 2) + 0.0 for v in mag_mg[i]]
        a = [round(float(v), 3) + 0.0 for v in accel_g[i]]
        sentences.append(emitters.os5000_sentence(h, p, r, tc, m, a))
        hs.append(h), ps.append(p), rs.append(r), ts.append(tc), ms.append(m), acs.append(a)
    nbytes = np.array([len(s) for s in sentences])
    t_rx = t + 0.002 + _tx_s(nbytes, cs.baud) + rng.exponential(0.0003, t.size)
    return CompassStream(t_s=t, t_rx_s=t_rx, sentences=sentences, heading_deg=np.array(hs), pitch_deg=np.array(ps),
                         roll_deg=np.array(rs), temp_c=np.array(ts), mag_mg=np.array(ms).reshape(-1, 3),
                         accel_g=np.array(acs).reshape(-1, 3), disturbed=disturbed)


# --------------------------------------------------------------------------- GPS
def _blunders(sc: Scenario, rng, duration_s: float) -> list[Blunder]:
    g, b = sc.gps, sc.gps.blunders
    out = []
    if b.rate_per_min <= 0:
        return out
    for w in g.windows:
        if w.kind != "degraded":
            continue
        t = w.start_s + rng.exponential(60.0 / b.rate_per_min) * 0.5
        while t < min(w.end_s, duration_s):
            length = rng.uniform(*b.duration_s)
            end = min(t + length, w.end_s)
            mag = rng.uniform(*b.magnitude_m)
            ang = rng.uniform(0.0, 2 * math.pi)
            out.append(Blunder(float(t), float(end), (float(mag * math.cos(ang)), float(mag * math.sin(ang)))))
            t = end + 2.0 + rng.exponential(60.0 / b.rate_per_min)
    return out


def simulate_gps(sc: Scenario, traj: Trajectory, seed: int, duration_s: float) -> tuple[list[GpsEpoch], list[Blunder]]:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 3]))
    g = sc.gps
    blunders = _blunders(sc, rng, duration_s)
    # start the fix epochs on the first whole UTC second at or after the scenario start
    first = (-sc.start_ns) % 1_000_000_000 / 1e9
    t = np.arange(first, duration_s + 1e-9, 1.0 / g.rate_hz)
    st = traj.state(t)
    unit = rng.normal(0.0, 1.0, 3)          # unit-variance Gauss-Markov state per axis (N, E, D)
    # the velocity noise's own unit state (N, E): white when speed_tau_s is 0, else Gauss-Markov
    phi_v = math.exp(-1.0 / (g.speed_tau_s * g.rate_hz)) if g.speed_tau_s > 0.0 else 0.0
    v_unit = None
    hdop = num = None
    epochs = []
    # the satellites in view, in the order they drop out as conditions worsen
    sky = rng.permutation([2, 5, 7, 9, 12, 13, 15, 18, 20, 21, 25, 26, 29, 31]).tolist()
    for i, ti in enumerate(t):
        cond = sc.gps_condition(float(ti))
        model = g.good if cond == "good" else g.degraded
        phi = math.exp(-1.0 / (model.tau_s * g.rate_hz))
        unit = phi * unit + math.sqrt(1.0 - phi * phi) * rng.normal(0.0, 1.0, 3)
        err = unit * np.array([model.sigma_h_m, model.sigma_h_m, model.sigma_v_m])
        blunder = False
        for b in blunders:
            if b.start_s <= ti < b.end_s:
                err = err + np.array([b.offset_ne_m[0], b.offset_ne_m[1], 0.0])
                blunder = True
        t_utc_ns = sc.start_ns + int(round(ti * 1e9))
        fix = None
        if cond != "absent":
            lo, hi = model.hdop
            hdop = float(np.clip((hdop if hdop is not None else rng.uniform(lo, hi)) + rng.normal(0, 0.05), lo, hi))
            n_lo, n_hi = model.num_sats
            num = int(np.clip((num if num is not None else rng.integers(n_lo, n_hi + 1))
                              + rng.choice([-1, 0, 0, 0, 0, 0, 1]), n_lo, n_hi))
            r_n, r_e = geodesy.radii_m(float(st.lat_rad[i]))
            h = float(st.h_m[i]) - err[2]
            lat = float(st.lat_deg[i]) + math.degrees(err[0] / (r_n + h))
            lon = float(st.lon_deg[i]) + math.degrees(err[1] / ((r_e + h) * math.cos(st.lat_rad[i])))
            draw = rng.normal(0.0, 1.0, 2)
            v_unit = draw if v_unit is None else phi_v * v_unit + math.sqrt(1.0 - phi_v * phi_v) * draw
            v = st.v_n[i, :2] + model.speed_sigma_mps * v_unit
            fix = {"lat_deg": lat, "lon_deg": lon, "alt_msl_m": h - g.geoid_sep_m, "geoid_sep_m": g.geoid_sep_m,
                   "num_sats": num, "hdop": hdop, "pdop": hdop * 1.6, "vdop": hdop * 1.3,
                   "speed_mps": float(np.hypot(*v)), "course_deg": math.degrees(math.atan2(v[1], v[0])) % 360.0,
                   "svs": sorted(sky[:num]),
                   "std_lat_m": model.sigma_h_m, "std_lon_m": model.sigma_h_m, "std_alt_m": model.sigma_v_m,
                   "range_rms_m": model.sigma_h_m * 0.7}
        else:
            hdop = num = v_unit = None
        sentences = emitters.nmea_epoch(g.talker, t_utc_ns, fix, gst=g.gst)
        t_rx, tx = [], float(ti) + g.latency_s
        for s in sentences:
            tx += len(s) * BITS_PER_BYTE / g.baud
            t_rx.append(tx + float(rng.exponential(0.0003)))
        epochs.append(GpsEpoch(float(ti), t_utc_ns, sentences, t_rx, cond, blunder, err, fix))
    return epochs, blunders


def simulate(sc: Scenario, seed: int, duration_s: float | None = None) -> Simulation:
    """All three devices' output for ``sc`` with random seed ``seed``, for ``duration_s`` (default: all)."""
    duration = sc.duration_s if duration_s is None else min(float(duration_s), sc.duration_s)
    traj = Trajectory(sc, duration)
    imu = simulate_imu(sc, traj, seed, duration)
    compass = simulate_compass(sc, traj, seed, duration)
    gps, blunders = simulate_gps(sc, traj, seed, duration)
    return Simulation(sc, seed, duration, traj, imu, compass, gps, blunders)


__all__ = ["simulate", "Simulation", "ImuStream", "CompassStream", "GpsEpoch", "Blunder", "ImuErrorFigures",
           "SiTables", "counts_from_si", "temperature_c", "earth_field_n", "disturbance_n"]
