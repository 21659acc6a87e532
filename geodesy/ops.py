"""The elementary operations the geodesy formulas are written with, for one number or for arrays.

Each formula of the package is written once, against a namespace ``ops``
chosen from its arguments by :func:`ops_for`: :data:`SCALAR` (the ``math``
module on Python floats) when every argument is a number, :data:`ARRAY`
(numpy ufuncs) otherwise. Two reasons for the scalar namespace: the fusion
filter calls these functions on single floats, where a numpy ufunc costs
about a microsecond of overhead against tens of nanoseconds for ``math``;
and the filter's results must stay bit-identical to what they were when it
used ``math`` (``np.sin`` and ``math.sin`` may differ in the last bit).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np


def _vec_scalar(*components) -> np.ndarray:
    return np.array(components, dtype=float)


def _vec_array(*components) -> np.ndarray:
    return np.stack(np.broadcast_arrays(*components), axis=-1)


def _mat_scalar(*rows) -> np.ndarray:
    return np.array(rows, dtype=float)


def _mat_array(*rows) -> np.ndarray:
    return np.stack([_vec_array(*row) for row in rows], axis=-2)


SCALAR = SimpleNamespace(
    sin=math.sin, cos=math.cos, tan=math.tan, sqrt=math.sqrt, atan2=math.atan2, hypot=math.hypot,
    radians=math.radians, asarray=float,
    where=lambda cond, a, b: a if cond else b,
    vec=_vec_scalar,   # components -> shape (3,)
    mat=_mat_scalar,   # rows of components -> shape (3, 3)
)
ARRAY = SimpleNamespace(
    sin=np.sin, cos=np.cos, tan=np.tan, sqrt=np.sqrt, atan2=np.arctan2, hypot=np.hypot,
    radians=np.radians, asarray=lambda x: np.asarray(x, dtype=float),
    where=np.where,
    vec=_vec_array,    # components of shape S -> shape S + (3,)
    mat=_mat_array,    # rows of components of shape S -> shape S + (3, 3)
)


def ops_for(*args) -> SimpleNamespace:
    """:data:`SCALAR` when every argument is a real number (numpy scalars included), else :data:`ARRAY`."""
    for a in args:
        if not isinstance(a, (float, int)):
            return ARRAY
    return SCALAR
