"""Where the unit points against the walking direction, from the gait itself.

A chest box sits a few degrees off the walking direction. The pedestrian
constraints (no lateral velocity, step speed along the walk) act along the
walking direction, so an offset the filter ignores becomes a steady sideways
drift in dead reckoning: 8 degrees is 14 % of the distance. The gait shows the
walking direction without GNSS: the body's horizontal acceleration swings
mostly along it (the surge of every step) and across it (the sway of every
stride), so the principal axes of the levelled horizontal specific force,
resolved in the unit's heading, are the walking axis and its normal. Their
angle from the unit's x axis, folded into +-45 degrees, is the offset. It is
learnt while walking, indoors as well as out.
"""

from __future__ import annotations

import math


class GaitAxis:
    """Exponentially weighted covariance of the horizontal specific force in the heading frame.

    Parameters
    ----------
    memory_samples : int
        Memory, IMU samples of walking (30 s at 100 Hz by default).
    min_samples : int
        Walking samples before an offset is given.
    min_anisotropy : float
        Ratio of the two principal variances below which the axes are not told apart.
    max_offset_rad : float
        Offsets beyond this are not believed (folded axes are ambiguous near 45 degrees).
    """

    def __init__(self, memory_samples: int = 3000, min_samples: int = 1500, min_anisotropy: float = 1.3,
                 max_offset_rad: float = math.radians(30.0)):
        self.alpha = 1.0 / memory_samples
        self.min_samples = min_samples
        self.min_anisotropy = min_anisotropy
        self.max_offset = max_offset_rad
        self.n = 0
        self.mx = self.my = 0.0
        self.sxx = self.syy = self.sxy = 0.0
        self.offset_rad = 0.0
        self.cos, self.sin = 1.0, 0.0

    def add(self, fwd: float, lat: float) -> None:
        """One walking sample: specific force along the unit's heading and across it (levelled), m/s^2."""
        a = self.alpha if self.n > 1.0 / self.alpha else 1.0 / (self.n + 1)
        self.n += 1
        dx, dy = fwd - self.mx, lat - self.my
        self.mx += a * dx
        self.my += a * dy
        self.sxx += a * (dx * dx - self.sxx)
        self.syy += a * (dy * dy - self.syy)
        self.sxy += a * (dx * dy - self.sxy)

    def update(self) -> float:
        """Re-estimate the offset (call once a step); returns it (rad, + means the walk is to the
        right of the unit's x axis)."""
        if self.n < self.min_samples:
            return self.offset_rad
        tr = self.sxx + self.syy
        det = self.sxx * self.syy - self.sxy * self.sxy
        disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
        big, small = tr / 2.0 + disc, tr / 2.0 - disc
        if small <= 0.0 or big / small < self.min_anisotropy:
            return self.offset_rad
        theta = 0.5 * math.atan2(2.0 * self.sxy, self.sxx - self.syy)   # the axis of the largest swing
        folded = (theta + math.pi / 4.0) % (math.pi / 2.0) - math.pi / 4.0
        if abs(folded) <= self.max_offset:
            self.offset_rad = folded
            self.cos, self.sin = math.cos(folded), math.sin(folded)
        return self.offset_rad

    def turn(self, c: float, s: float) -> tuple[float, float]:
        """(cos, sin) of the unit's heading turned to the walking direction."""
        return c * self.cos - s * self.sin, s * self.cos + c * self.sin
