"""The consistency a consistent filter shows walk by walk under a slow GNSS error (bench/consistency.py)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.consistency import factor_for, nees_rms, shares, simulate


@pytest.mark.parametrize("blunders", [False, True])
def test_the_filter_is_consistent_yet_its_worst_decile_of_walks_is_below_the_mean(blunders):
    groups = simulate(0.1, walks=600, rng=np.random.default_rng(5), sigma_m=6.0 if blunders else 3.0,
                      blunders=blunders)
    assert sum(len(e) for e, _ in groups) == 2 * 600          # both axes of every walk
    # its model is the truth's: errors over sigmas have unit RMS, and 2 sigma holds 95 % over all walks
    assert 0.93 < nees_rms(groups) < 1.07
    s = shares(groups)
    assert len(s) == 600 and 0.935 < s.mean() < 0.97
    # one walk's slow error is a few draws: its share scatters, and the worst decile sits well below
    assert np.percentile(s, 10) < 0.9 < s.mean()
    k = factor_for(groups)
    assert 1.0 < k < 1.3 and np.percentile(shares(groups, k), 10) >= 0.9


def test_a_filter_that_claims_too_much_shows_it():
    """The measure can fail: sigma reported at 0.7 of the consistent one puts the errors outside."""
    groups = simulate(0.1, walks=300, rng=np.random.default_rng(6))
    shrunk = [(e, 0.7 * s) for e, s in groups]
    assert nees_rms(shrunk) > 1.3 and shares(shrunk).mean() < 0.85
