"""The ideal filter the benchmarks compare fused / GNSS-only with (bench/ideal.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import campaign
from bench.ideal import (error_before, ideal_blunder_max, ideal_in_2sigma, ideal_rms, ideal_smoothed_error,
                         max_in_windows, perfect_dr_errors)


def test_a_constant_bias_cannot_be_averaged_away():
    t = np.arange(300.0)
    err = perfect_dr_errors(np.full(300, 3.0), t, 60.0, 3.0, 0.5)
    assert err[-1] == pytest.approx(3.0, abs=0.05)


def test_white_noise_is_averaged_down_like_a_running_mean():
    rng = np.random.default_rng(7)
    e = rng.normal(0.0, 2.0, (400, 2))
    rms_gnss = float(np.sqrt(np.mean(np.sum(e ** 2, axis=1))))
    ideal = ideal_rms(e, np.arange(400.0), 60.0, 1e-3, 2.0)
    # running mean of white noise: sigma sqrt(mean(1/k)) ~ 0.12 sigma over 400 fixes
    assert 0.05 * rms_gnss < ideal < 0.2 * rms_gnss


def test_a_slow_error_leaves_more_than_a_white_one():
    rng = np.random.default_rng(3)
    t = np.arange(240.0)
    a = np.exp(-1.0 / 60.0)
    slow = np.zeros((240, 2))
    slow[0] = rng.normal(0.0, 3.0, 2)
    for k in range(1, 240):
        slow[k] = a * slow[k - 1] + rng.normal(0.0, 3.0 * np.sqrt(1 - a * a), 2)
    white = rng.normal(0.0, 3.0, (240, 2))
    ratio = lambda e, sc, sw: ideal_rms(e, t, 60.0, sc, sw) / np.sqrt(np.mean(np.sum(e ** 2, 1)))  # noqa: E731
    assert ratio(slow, 3.0, 0.01) > 2.0 * ratio(white, 1e-3, 3.0)


def test_skipped_fixes_do_not_move_it():
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, 1.0, 100)
    use = np.ones(100, bool)
    use[50] = False
    spiked = e.copy()
    spiked[50] = 60.0
    t = np.arange(100.0)
    assert np.allclose(perfect_dr_errors(spiked, t, 30.0, 1.0, 1.0, use), perfect_dr_errors(e, t, 30.0, 1.0, 1.0, use))


def test_the_ideal_smoother_of_white_noise_is_the_mean_of_every_fix():
    rng = np.random.default_rng(11)
    e = rng.normal(0.0, 2.0, (200, 2)) + [1.0, -0.5]
    t = np.concatenate([np.arange(100.0), 220.0 + np.arange(100.0)])      # an outage between
    mean_error = float(np.hypot(*e.mean(axis=0)))
    assert ideal_smoothed_error(e, t, 60.0, 1e-3, 2.0) == pytest.approx(mean_error, abs=0.01)


def test_the_ideal_smoother_uses_both_sides_of_an_outage():
    rng = np.random.default_rng(5)
    t = np.concatenate([np.arange(70.0), 190.0 + np.arange(64.0)])
    a = np.exp(-1.0 / 60.0)
    smoothed, forward = [], []
    for _ in range(40):
        e = np.zeros((len(t), 2))
        e[0] = rng.normal(0.0, 3.0, 2)
        for k in range(1, len(t)):
            ak = a ** (t[k] - t[k - 1])
            e[k] = ak * e[k - 1] + rng.normal(0.0, 3.0 * np.sqrt(1 - ak * ak), 2)
        before = np.column_stack([perfect_dr_errors(e[:70, i], t[:70], 60.0, 3.0, 0.01) for i in range(2)])
        # the forward ideal filter at the outage's start against the smoother that also has the fixes after
        smoothed.append(ideal_smoothed_error(e, t, 60.0, 3.0, 0.01))
        forward.append(float(np.hypot(*before[-1])))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
    # over 40 walks about 2.5 m against 3.5 m (a forward-only smoother would give the same)
    assert rms(smoothed) < 0.8 * rms(forward)


def test_the_ideal_filter_is_consistent_when_the_condition_changes():
    """Good fixes (2 m) for 20 s, then degraded (4 m) with the same slow unit process scaled, as
    the simulator draws it: the ideal filter's own sigma covers its error (the model with a
    bias that relaxed to the new sigma over tau was over-confident there)."""
    rng = np.random.default_rng(9)
    t = np.arange(200.0)
    sigma = np.where(t < 20.0, 2.0, 4.0)
    a = np.exp(-1.0 / 100.0)
    per_walk = []
    for _ in range(60):
        u = np.zeros((200, 2))
        u[0] = rng.normal(0.0, 1.0, 2)
        for k in range(1, 200):
            u[k] = a * u[k - 1] + rng.normal(0.0, np.sqrt(1 - a * a), 2)
        per_walk.append(ideal_in_2sigma(u * sigma[:, None], t, 100.0, sigma, 0.01))
    assert 0.92 < np.mean(per_walk) < 0.99
    # 0.96 here; the relaxing model's worst decile was 0.86
    assert np.percentile(per_walk, 10) > 0.9


def test_the_error_carried_into_an_outage_uses_only_the_fixes_before_it():
    rng = np.random.default_rng(1)
    e = rng.normal(0.0, 2.0, (50, 2))
    t = np.arange(50.0)
    late = e.copy()
    late[31:] += 40.0                     # what comes after the outage starts changes nothing
    want = np.hypot(*(perfect_dr_errors(e[:31, i], t[:31], 60.0, 2.0, 0.01)[-1] for i in range(2)))
    assert error_before(late, t, 60.0, 2.0, 0.01, t_end_s=30.5) == pytest.approx(want)
    assert error_before(e, t, 60.0, 2.0, 0.01, t_end_s=-1.0) is None


def test_the_blunder_window_maximum_looks_inside_the_windows_only_and_skips_the_blunders():
    rng = np.random.default_rng(5)
    t = np.arange(120.0)
    e = rng.normal(0.0, 1.0, (120, 2))
    use = np.ones(120, bool)
    use[80:85] = False
    spiked = e.copy()
    spiked[80:85] = 60.0               # blunders it knows and skips
    spiked[100:] += 30.0               # a bad stretch after the window
    en = perfect_dr_errors(e[:, 0], t, 60.0, 1e-3, 1.0, use)
    ee = perfect_dr_errors(e[:, 1], t, 60.0, 1e-3, 1.0, use)
    want = float(np.hypot(en, ee)[80:88].max())
    got = max_in_windows(spiked, t, 60.0, 1e-3, 1.0, use=use, windows_s=[(80.0, 87.0)])
    assert got == pytest.approx(want) and got < 1.0
    assert max_in_windows(spiked, t, 60.0, 1e-3, 1.0, use=use, windows_s=[(80.0, 119.0)]) > 5.0
    assert max_in_windows(e, t, 60.0, 1e-3, 1.0, windows_s=[(500.0, 510.0)]) is None


def test_a_simulated_walk_with_blunders_has_an_ideal_blunder_maximum(tmp_path):
    from simulator.batch import write_batch

    base = json.loads((campaign.SCENARIO_DIR / "test1.json").read_text())
    variant = campaign.randomise(base, np.random.default_rng(1001))
    path = tmp_path / "test1.json"
    path.write_text(json.dumps(variant))
    batch = write_batch(str(path), 1001, tmp_path)
    from bench.evaluate import load, ned_errors

    tracks = load(batch)
    en, ee, _ = ned_errors(tracks.gps, tracks.truth)
    got = ideal_blunder_max(batch, variant)
    # the blunder windows are read from the recording (a fix falls inside them) and the ideal
    # filter's error there is its ordinary one, far below the blunders (which it skips: the
    # window test above proves the skipping; a white-noise ideal would average them down anyway)
    assert got is not None and 0.0 < got < 0.5 * float(np.hypot(en, ee).max())


def test_campaign_scores_a_simulated_walk_against_it(tmp_path):
    from simulator.batch import write_batch

    base = json.loads((campaign.SCENARIO_DIR / "test2.json").read_text())
    variant = campaign.randomise(base, np.random.default_rng(1000))
    path = tmp_path / "test2.json"
    path.write_text(json.dumps(variant))
    batch = write_batch(str(path), 1000, tmp_path, duration_s=150.0)
    ideal = campaign.ideal_gps_rms(batch, variant)
    from bench.evaluate import load, ned_errors

    tracks = load(batch)
    en, ee, _ = ned_errors(tracks.gps, tracks.truth)
    gps_rms = float(np.sqrt(np.mean(en ** 2 + ee ** 2)))
    # a pure Gauss-Markov error over 150 s: the ideal filter takes off part of it, not all
    assert 0.1 * gps_rms < ideal < 1.05 * gps_rms


def test_only_the_exact_model_reads_the_offset_from_a_change_of_condition():
    """The simulator scales one slow error by the condition's sigma: an ideal filter that knows it
    tells the offset from the slow error by two conditions' fixes; the blind one (a new,
    independent slow error at the change, what a receiver's user can assume) cannot, and keeps
    the slow error as its own."""
    rng = np.random.default_rng(4)
    t = np.arange(200.0)
    sig = np.where(t < 100, 1.0, 4.0)
    exact, blind = [], []
    for _ in range(20):
        u = np.zeros(200)
        u[0] = rng.normal()
        a = np.exp(-1.0 / 300.0)
        for k in range(1, 200):
            u[k] = a * u[k - 1] + rng.normal(0.0, np.sqrt(1 - a * a))
        e = sig * u + rng.normal(0.0, 0.01, 200)    # the walker's true offset is zero
        exact.append(abs(perfect_dr_errors(e, t, 300.0, sig, 0.01)[-1]))
        blind.append(abs(perfect_dr_errors(e, t, 300.0, sig, 0.01, blind=True)[-1]))
    assert np.mean(exact) < 0.2 and np.mean(blind) > 3.0 * np.mean(exact)
    # one condition throughout: the two are the same filter
    e = rng.normal(0.0, 1.0, 200)
    assert np.allclose(perfect_dr_errors(e, t, 60.0, 1.0, 0.5), perfect_dr_errors(e, t, 60.0, 1.0, 0.5, blind=True))
