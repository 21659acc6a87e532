"""The real walk (shared/data/realwalk: consumer MEMS IMU, u-blox RTK, no compass) through the product.

What must hold on data the filter was not tuned on: it aligns by itself (heading from the GNSS
course), uses every RTK fix (none refused), and after a 30 s outage reports a sigma that covers
the error. The accuracy itself is measured by ``python -m bench.realwalk`` (make bench).
"""

from __future__ import annotations

import pytest

from bench import realwalk

pytestmark = pytest.mark.skipif(not realwalk.DATA.is_dir(), reason="../shared/data/realwalk not present")


@pytest.fixture(scope="module")
def walk():
    return realwalk.load_walk()


def test_the_walk_converts_to_body_frame_samples_and_fixes(walk):
    imu, gnss = walk.imu, walk.gnss
    assert 95 < len(imu) / (imu[-1, 0] - imu[0, 0]) < 110            # duplicates gone: ~100 Hz
    rest = imu[: 500]                                                  # standing at the start
    assert abs(rest[:, 3].mean() + 9.8) < 0.3 and abs(rest[:, 1:3].mean(axis=0)).max() < 0.5
    assert 500 < len(gnss) < 560 and set(gnss[:, 4]) <= {1.0, 2.0, 5.0}


def test_outage30_aligns_by_itself_fuses_every_rtk_fix_and_sigma_covers_the_error(walk, tmp_path):
    res = realwalk.run_case(walk, "outage30", 0, tmp_path)
    c = res["counters"]
    assert c.get("aligned") == 1 and c.get("heading_from_gnss") == 1
    assert c.get("aid_gps_pos_rejected", 0) == 0
    assert res["rms_outside_m"] < 1.0
    (end,) = res["window_ends"]
    assert end["end_error_m"] <= 2.5 * end["sigma_h_m"], end
