"""Magnetic-field monitor: is the field the compass measures the one its heading can be trusted in?

The compass's heading is only as good as the field it measures. Steel and
wiring nearby change both the field's strength and its dip; so does a
building whose field is weaker (or stronger) everywhere. The monitor keeps a
reference (strength, dip) — configured, or the median of the first 20
samples — and says how far each sample is from it, in tolerances
(``closeness`` <= 1: clean). A sample refused for its field that is *steady*
over ``relearn_s`` while its heading agrees with the gyro-propagated yaw is
the building's own field, not a local disturbance: it becomes the reference.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np


class MagneticFieldMonitor:
    """Reference field, closeness of each sample to it, and re-learning it.

    Parameters
    ----------
    ref_ut, dip_deg : float or None
        Reference strength (uT) and dip (deg); learnt from the first samples when None.
    norm_tol : float
        Strength tolerance, relative to the reference.
    dip_tol_deg : float
        Dip tolerance, deg.
    relearn_s : float
        How long an off-reference field must stay steady (and the heading agree) to be learnt.
    """

    LEARN_N = 20

    def __init__(self, ref_ut: float | None, dip_deg: float | None, norm_tol: float, dip_tol_deg: float,
                 relearn_s: float):
        self.ref = (ref_ut, dip_deg)
        self.norm_tol, self.dip_tol_deg, self.relearn_s = norm_tol, dip_tol_deg, relearn_s
        self._first: list = []
        self._off: deque = deque()     # (t_ns, strength, dip, innovation) of samples refused for their field

    def closeness(self, mag_b_ut, C_nb: np.ndarray) -> tuple[float, tuple[float, float]]:
        """(closeness, (strength uT, dip deg)) of a body-frame field sample; 0 when there is none."""
        if mag_b_ut is None:
            return 0.0, (0.0, 0.0)
        m_n = C_nb @ np.asarray(mag_b_ut, float)
        norm = float(np.linalg.norm(m_n))
        if norm <= 0.0:
            return math.inf, (0.0, 0.0)
        dip = math.degrees(math.atan2(m_n[2], math.hypot(m_n[0], m_n[1])))
        ref_norm, ref_dip = self.ref
        if ref_norm is None or ref_dip is None:
            self._first.append((norm, dip))
            if len(self._first) < self.LEARN_N:
                return 0.0, (norm, dip)
            arr = np.array(self._first)
            self.ref = (ref_norm if ref_norm is not None else float(np.median(arr[:, 0])),
                        ref_dip if ref_dip is not None else float(np.median(arr[:, 1])))
            ref_norm, ref_dip = self.ref
        return max(abs(norm - ref_norm) / (self.norm_tol * ref_norm),
                   abs(dip - ref_dip) / self.dip_tol_deg), (norm, dip)

    def clean(self) -> None:
        """A sample in the reference field: the run of off-reference samples is broken."""
        self._off.clear()

    def maybe_relearn(self, t_ns: int, field: tuple[float, float], innovation_rad: float,
                      agree_rad: float, spread_rad: float) -> bool:
        """Note a sample refused for its field; True when the field was re-learnt.

        ``agree_rad``: how close the mean heading innovation must be to zero;
        ``spread_rad``: how steady the innovations must be.
        """
        off = self._off
        off.append((t_ns, field[0], field[1], innovation_rad))
        while off and t_ns - off[0][0] > self.relearn_s * 1e9:
            off.popleft()
        if len(off) < self.LEARN_N or t_ns - off[0][0] < 0.9 * self.relearn_s * 1e9:
            return False
        arr = np.array([(n, d, z) for _, n, d, z in off])
        steady = (arr[:, 0].std() < 0.5 * self.norm_tol * arr[:, 0].mean()
                  and arr[:, 1].std() < 0.5 * self.dip_tol_deg)
        agrees = abs(float(arr[:, 2].mean())) < agree_rad and float(arr[:, 2].std()) < spread_rad
        if not (steady and agrees):
            return False
        self.ref = (float(np.median(arr[:, 0])), float(np.median(arr[:, 1])))
        off.clear()
        return True
