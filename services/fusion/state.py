"""The error state of the filter, declared once as named blocks.

Every index into the state vector or the covariance is derived from this
declaration (PX4 EKF2 style); no module writes a bare ``x[6:9]``.

Error conventions (all "estimate minus truth"):

- ``pos``  (3) position error in the local NED frame, m;
- ``vel``  (3) velocity error, NED, m/s;
- ``att``  (3) attitude error ``phi`` (NED, rad) with ``C_nb_hat = (I - [phi x]) C_nb``;
- ``ba``   (3) accelerometer bias error, body, m/s^2;
- ``bg``   (3) gyro bias error, body, rad/s;
- ``step`` (1) step-length error, m (learnt while GPS is good, used by the step-speed aid);
- ``gps``  (3) error of the estimated GPS position bias, NED, m: the receiver's error is
  strongly time-correlated (multipath, atmosphere: first-order Gauss-Markov, tens of
  seconds), so fusing fixes as white noise would make the filter over-confident.
- ``mount`` (1) error of the angle from the unit's x axis to the walking direction, rad: a
  chest box sits a few degrees off, and the pedestrian constraints act along the walking
  direction, so an offset nobody estimates is a steady sideways drift in dead reckoning.
  A random constant (it changes only when the unit is re-strapped): observable against
  GNSS through the lateral constraint, and from the gait's own axes indoors.
"""

from __future__ import annotations


class StateLayout:
    """Named blocks of the error state with derived slices.

    Attributes
    ----------
    pos, vel, att, ba, bg, step : slice
        Slices of the state vector, derived from ``BLOCKS``.
    N : int
        Size of the state vector.
    """

    BLOCKS: tuple[tuple[str, int], ...] = (
        ("pos", 3),
        ("vel", 3),
        ("att", 3),
        ("ba", 3),
        ("bg", 3),
        ("step", 1),
        ("gps", 3),
        ("mount", 1),
    )

    def __init__(self):
        start = 0
        self.names: list[str] = []
        for name, size in self.BLOCKS:
            setattr(self, name, slice(start, start + size))
            self.names.append(name)
            start += size
        self.N = start

    def index(self, name: str, component: int = 0) -> int:
        """Integer index of one component of a block (for scalar H entries)."""
        block = getattr(self, name)
        if not 0 <= component < block.stop - block.start:
            raise IndexError(f"block {name} has no component {component}")
        return block.start + component


NORTH, EAST, DOWN = 0, 1, 2
"""Components of the NED blocks (``pos``, ``vel``, ``att``, ``gps``): ``S.index("pos", DOWN)``.
The ``DOWN`` component of ``att`` is the yaw error."""

S = StateLayout()
