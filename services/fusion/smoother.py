"""Fixed-interval (Rauch-Tung-Striebel) smoother over the forward closed-loop error-state filter.

The forward filter (``fusion offline``) logs, per covariance step ``k`` (one
:meth:`~.ekf.ErrorStateEKF.propagate`): the filtered covariance before it
``P_k`` (after every update of step ``k-1``), the transition ``Phi_k``, the
process noise ``q_k`` (diagonal), and ``u_k``, the sum of the error estimates
fed back into the nominal state by the updates that follow it. It also logs
the filter's own navigation state at the output instants.

Closed loop, the filtered error after each feedback is zero, so the backward
pass carries only the smoothed error ``s_k`` relative to the nominal state
after step ``k``'s updates (RTS with the same resets, Groves 2013 sec. 3.4.2;
Shin 2005 for the error-state form)::

    P_pred = Phi_k+1 P_k+1 Phi_k+1' + Q       (the prior of step k+1, rebuilt)
    C      = P_k+1 Phi_k+1' P_pred^-1          (P_k+1: filtered, before that propagate)
    s_k    = C (s_k+1 + u_k+1)                  (u: what step k+1's updates fed back)
    Ps_k   = P_k+1 + C (Ps_k+1 - P_pred) C'

with ``s = 0`` and ``Ps`` = the filtered covariance at the end. Noise added at once
(``add_noise``: the GNSS error gains a part when the receiver's stated sigma grows, the
position is widened when GNSS is re-acquired or comes back after dead reckoning) is a step ``x+ = x + w`` that later fixes reach
back across. A re-initialisation
of some states (``reset_block``: a heading taken from the GNSS course, a
restart after divergence) is logged as a step of its own whose transition has
those states' rows zero and whose noise is their new variance (exactly the
covariance ``reset_block`` leaves): what was known of them does not carry
back across it, what is known of the others does. A step whose updates held the
yaw as a consider state (unknown yet, before the compass or the GNSS course gives
it: Schmidt's update is no conditioning, its covariance need not fall below the
prior) is held (``hold``): the smoothed state there is the filter's own and
nothing is carried back across it.

Smoothed navigation state at an output instant ``t`` in step ``k``: the
filter's state at ``t`` with ``s_k`` removed (position also by the velocity
error times ``t - t_k``), sigmas from ``Ps_k``. Memory per step: two float32
20 x 20 matrices and two float64 vectors (3.5 kB: 200 MB for an hour at the
usual 16 steps a second).
"""

from __future__ import annotations

import math

import numpy as np

from .state import DOWN, EAST, NORTH, S
from .strapdown import dcm_to_euler, quat_from_euler, quat_to_dcm, rotate_nav

_CHUNK = 4096
DTYPE = np.float32


class SmootherLog:
    """What the backward pass needs from the forward run, in preallocated chunks."""

    def __init__(self, n: int = S.N):
        self.n = n
        self._P: list[np.ndarray] = []
        self._Phi: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._u: list[np.ndarray] = []
        self._t: list[np.ndarray] = []
        self._hold: list[np.ndarray] = []
        self.steps = 0
        self.final_P: np.ndarray | None = None
        self.navs: list[tuple[int, int, dict]] = []     # (t_ns, step index, filter nav fields)

    def _slot(self) -> tuple[int, int]:
        k = self.steps
        c, i = divmod(k, _CHUNK)
        if c == len(self._P):
            n = self.n
            self._P.append(np.empty((_CHUNK, n, n), DTYPE))
            self._Phi.append(np.empty((_CHUNK, n, n), DTYPE))
            self._q.append(np.zeros((_CHUNK, n)))
            self._u.append(np.zeros((_CHUNK, n)))
            self._t.append(np.zeros(_CHUNK, np.int64))
            self._hold.append(np.zeros(_CHUNK, bool))
        return c, i

    def propagate(self, t_ns: int | None, P_before: np.ndarray, Phi: np.ndarray, q: np.ndarray) -> None:
        """One step ``P <- Phi P Phi' + diag(q)`` (``t_ns`` None: at the previous step's time)."""
        if t_ns is None:
            t_ns = int(self._get(self._t, self.steps - 1)) if self.steps else 0
        c, i = self._slot()
        self._P[c][i] = P_before
        self._Phi[c][i] = Phi
        self._q[c][i] = q
        self._t[c][i] = t_ns
        self.steps += 1

    def feedback(self, dx: np.ndarray) -> None:
        """An update fed ``dx`` back into the nominal state (after the latest propagate)."""
        if self.steps:
            c, i = divmod(self.steps - 1, _CHUNK)
            self._u[c][i] += dx

    def hold(self) -> None:
        """The latest step's updates were no Kalman update the backward pass can run back through
        (a yaw still unknown, held as a consider state): nothing is carried back across it."""
        if self.steps:
            c, i = divmod(self.steps - 1, _CHUNK)
            self._hold[c][i] = True

    def nav(self, t_ns: int, fields: dict) -> None:
        self.navs.append((t_ns, self.steps - 1, fields))

    def _get(self, arrs, k):
        c, i = divmod(k, _CHUNK)
        return arrs[c][i]

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for arrs in (self._P, self._Phi, self._q, self._u, self._t, self._hold) for a in arrs)


def smooth(log: SmootherLog, final_P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Backward pass: ``(s, Ps_diag)`` per step, shapes (steps, N) and (steps, N).

    ``s[k]`` is the smoothed error (estimate minus truth) of the nominal state after
    step ``k``'s updates; ``Ps_diag[k]`` its variances.
    """
    K, N = log.steps, log.n
    s_out = np.zeros((K, N))
    var_out = np.zeros((K, N))
    if K == 0:
        return s_out, var_out
    s = np.zeros(N)
    Ps = np.array(final_P, float)
    var_out[K - 1] = np.diag(Ps)
    for k in range(K - 2, -1, -1):
        nxt = k + 1
        P_f = log._get(log._P, nxt).astype(float)      # filtered covariance after step k's updates
        if log._get(log._hold, nxt):
            # step k+1's updates held the yaw as a consider state (unknown, +-180 deg): the filtered
            # covariance after them is not below the prior (Schmidt's update is no conditioning),
            # and the backward pass would make sigmas larger than the filter's and a track worse
            # than it (the real walk before its heading: 3.1 m off the RTK fixes the filter held
            # to centimetres). The smoothed state there is the filter's own.
            s = np.zeros(N)
            Ps = P_f
            s_out[k] = s
            var_out[k] = np.diag(Ps)
            continue
        Phi = log._get(log._Phi, nxt).astype(float)
        P_pred = Phi @ P_f @ Phi.T
        P_pred[np.diag_indices(N)] += log._get(log._q, nxt)
        P_pred = 0.5 * (P_pred + P_pred.T)
        try:
            C = np.linalg.solve(P_pred, Phi @ P_f).T          # P_f Phi' P_pred^-1 (P symmetric)
        except np.linalg.LinAlgError:
            C = P_f @ Phi.T @ np.linalg.pinv(P_pred)
        s = C @ (s + log._get(log._u, nxt))
        Ps = P_f + C @ (Ps - P_pred) @ C.T
        Ps = 0.5 * (Ps + Ps.T)
        s_out[k] = s
        var_out[k] = np.diag(Ps)
    return s_out, var_out


def _corrected_euler_deg(roll_deg: float, pitch_deg: float, yaw_deg: float, phi: np.ndarray):
    """Euler angles (deg) of the attitude with the error ``phi`` (NED, rad) removed, by the
    rotation the forward filter's feedback applies (``C_nb_hat = (I - [phi x]) C_nb``, so
    ``C_nb = (I + [phi x]) C_nb_hat``: a yaw error ``phi_D`` leaves the estimate's yaw ``phi_D``
    short of the truth)."""
    q = quat_from_euler(*(math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg)))
    roll, pitch, yaw = dcm_to_euler(quat_to_dcm(*rotate_nav(*q, *(float(v) for v in phi))))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw) % 360.0


def smoothed_navs(log: SmootherLog, final_P: np.ndarray) -> list[dict]:
    """The logged filter NavStates with the smoothed error removed (``source`` "smoothed")."""
    s_all, var_all = smooth(log, final_P)
    out = []
    for t_ns, k, nav in log.navs:
        # dead reckoning's step-scale and mounting variance beyond what P holds of them (the
        # filter adds it to its own sigma from outside P): where the recording ends in dead
        # reckoning nothing after it narrows it; where GNSS comes back, P's tie to K and the
        # mounting is what the backward pass can correct the outage with, and the rest of the
        # first fix's mismatch went into the position widened on return, a step at that fix
        # that nothing before it shares. So it stays in the smoothed sigma as it was
        dr_var = np.asarray(nav.get("_dr_var") or np.zeros(3), float)
        nav = dict(nav, source="smoothed")
        nav.pop("_dr_var", None)
        if k < 0 or nav.get("lat_deg") is None:
            out.append(nav)
            continue
        s, var = s_all[k], np.maximum(var_all[k], 0.0)
        ahead = (t_ns - int(log._get(log._t, k))) * 1e-9
        dpos = s[S.pos] + s[S.vel] * ahead           # the step's error carried to t
        lat = math.radians(nav["lat_deg"])
        r_n, r_e = nav.pop("_radii")
        nav["lat_deg"] = nav["lat_deg"] - math.degrees(dpos[NORTH] / r_n)
        nav["lon_deg"] = nav["lon_deg"] - math.degrees(dpos[EAST] / (r_e * math.cos(lat)))
        nav["h_m"] = nav["h_m"] + float(dpos[DOWN])
        nav["vel_ned_mps"] = [float(v - d) for v, d in zip(nav["vel_ned_mps"], s[S.vel])]
        nav["roll_deg"], nav["pitch_deg"], nav["yaw_deg"] = _corrected_euler_deg(
            nav["roll_deg"], nav["pitch_deg"], nav["yaw_deg"], s[S.att])
        nav["pos_std_ned_m"] = np.sqrt(var[S.pos] + var[S.vel] * ahead * ahead + dr_var).tolist()
        nav["vel_std_ned_mps"] = np.sqrt(var[S.vel]).tolist()
        nav["att_std_deg"] = np.degrees(np.sqrt(var[S.att])).tolist()
        out.append(nav)
    for nav in out:
        nav.pop("_radii", None)
    return out
