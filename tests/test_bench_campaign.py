"""The campaign's switched-on-while-walking walks: the recording a unit switched on late would have."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import campaign
from bus_schema import keys
from bus_schema.mcap import iter_records, read_metadata
from simulator.batch import write_batch


def test_cut_recording_drops_every_sensor_message_before_switch_on_and_keeps_the_truth(tmp_path):
    batch = write_batch("test2", 3, tmp_path, duration_s=40.0)
    first = next(iter_records(batch)).log_time_ns
    on_ns = first + 25_000_000_000
    cut = tmp_path / "cut.mcap"
    campaign.cut_recording(batch, cut, on_ns)
    kinds = {"before": set(), "after": set()}
    for rec in iter_records(cut):
        kinds["before" if rec.log_time_ns < on_ns else "after"].add(keys.parse(rec.topic).kind)
    assert kinds["before"] == {"truth"}
    assert {"sensor", "truth"} <= kinds["after"]
    assert read_metadata(cut) == read_metadata(batch)
    n_in = sum(1 for r in iter_records(batch) if r.log_time_ns >= on_ns)
    assert sum(1 for r in iter_records(cut) if r.log_time_ns >= on_ns) == n_in


def test_a_switched_on_walk_is_scored_after_it_settles(tmp_path):
    row = campaign.run_switch_on(("test2", 1001, str(tmp_path), {}, {}))
    assert 5.0 < row["on_s"] < 232.0 - 2 * campaign.SWITCH_ON_SETTLE_S
    assert row["first_nav_after_s"] < 5.0          # it aligned on the move, not at the next stop
    assert not row["diverged"] and row["rms_m"] < 2.0 * row["gps_rms_m"]
    assert 0.0 < row["ideal_rms_m"] < 3.0 * row["gps_rms_m"]
    assert not list(tmp_path.iterdir())            # its files are gone
    json.dumps(row)
    assert np.isfinite(row["rms_m"])


def test_a_clean_field_variant_is_the_same_walk_without_its_disturbances():
    """``--pin disturbance_scale=0``: the magnetic disturbances go, nothing else of the variant moves."""
    base = json.loads((campaign.SCENARIO_DIR / "test3.json").read_text())
    drawn = campaign.randomise(base, np.random.default_rng(1021))
    clean = campaign.randomise(base, np.random.default_rng(1021), {"disturbance_scale": 0.0})
    assert [d["strength_ut"] for d in clean["magnetic"]["disturbances"]] == [0.0, 0.0, 0.0]
    assert all(d["strength_ut"] > 0.0 for d in drawn["magnetic"]["disturbances"])
    for key in ("gait", "walk", "gps", "temperature"):
        assert clean[key] == drawn[key], key


def test_the_receivers_speed_noise_is_drawn_per_walk_for_both_conditions():
    base = json.loads((campaign.SCENARIO_DIR / "test1.json").read_text())
    drawn = [campaign.randomise(base, np.random.default_rng(seed)) for seed in range(1000, 1030)]
    good = np.array([v["gps"]["good"]["speed_sigma_mps"] for v in drawn])
    degraded = np.array([v["gps"]["degraded"]["speed_sigma_mps"] for v in drawn])
    assert 0.055 < good.min() and good.max() < 0.16 and good.max() / good.min() > 2.0
    assert np.allclose(degraded / good, 0.3 / 0.08)                # one receiver, both conditions


def test_the_receivers_rate_is_drawn_per_walk_at_a_baud_it_fits_in():
    from simulator import scenario

    base = json.loads((campaign.SCENARIO_DIR / "test2.json").read_text())
    drawn = [campaign.randomise(base, np.random.default_rng(seed)) for seed in range(1000, 1030)]
    rates = [v["gps"]["rate_hz"] for v in drawn]
    assert set(rates) == set(scenario.GPS_RATES_HZ)
    for v in drawn:
        sc = scenario.parse(v)                     # the receiver's sentences fit in its baud
        smaller = [b for b in scenario.GPS_BAUDS if b < sc.gps.baud]
        assert not smaller or scenario.GPS_EPOCH_BYTES * sc.gps.rate_hz > smaller[-1] / 10.0
        assert 0.0 <= sc.gps.speed_tau_s <= 1.0


def test_the_smoother_summary_counts_only_outages_with_gnss_after():
    def outage(end, smoothed, ideal, inside, after=True):
        return {"end_error_m": end, "smoothed_max_m": smoothed, "ideal_smoothed_m": ideal,
                "smoothed_in_2sigma": inside, "gnss_after": after}

    walks = [{"outages": [outage(10.0, 4.0, 2.0, 1.0), outage(4.0, 3.0, 1.0, 0.5)]},
             {"outages": [outage(6.0, 2.5, 4.0, 0.9), outage(9.0, 1.0, 1.0, 0.1, after=False)]},
             {"outages": []}]
    s = campaign.smoother_summary(walks)
    assert s["smoothed_outages"] == 3                 # the outage to the end has nothing to smooth with
    assert s["smoothed_goal_met"] == 2                # 4 <= 5 and 2.5 <= 3; not 3 > 2
    assert s["smoothed_goal_reachable"] == 2          # the ideal smoother: 2 <= 5, 1 <= 2; not 4 > 3
    assert s["smoothed_in_2sigma_p10"] == pytest.approx(0.58)
    assert campaign.smoother_summary([{"outages": []}]) == {"smoothed_outages": 0}


def test_the_means_per_receiver_rate_keep_the_rates_apart():
    walks = [{"gps_rate_hz": 1.0, "fused_rms_m": 2.0, "gps_rms_m": 4.0, "fused_in_2sigma": 1.0,
              "blunder_fused_max_m": 6.0, "outages": []},
             {"gps_rate_hz": 10.0, "fused_rms_m": 3.0, "gps_rms_m": 4.0, "fused_in_2sigma": 0.8,
              "blunder_fused_max_m": 9.0, "outages": [{"end_error_m": 5.0}]},
             {"gps_rate_hz": 10.0, "fused_rms_m": 5.0, "gps_rms_m": 4.0, "fused_in_2sigma": 0.6,
              "blunder_fused_max_m": None, "outages": [{"end_error_m": 7.0}]}]
    rates = campaign.by_rate(walks)
    assert list(rates) == [1.0, 10.0]
    assert rates[1.0] == {"walks": 1, "fused_over_gps": 0.5, "blunder_max_m": 6.0, "outage_end_m": None,
                          "in_2sigma": 1.0}
    assert rates[10.0]["fused_over_gps"] == pytest.approx(1.0) and rates[10.0]["blunder_max_m"] == 9.0
    assert rates[10.0]["outage_end_m"] == 6.0 and rates[10.0]["in_2sigma"] == pytest.approx(0.7)
