"""Scenario files: the shipped ones load; bad files give a one-line reason naming the field."""

import copy
import json

import numpy as np
import pytest

from simulator import devices, scenario
from simulator.scenario import ScenarioError


def test_shipped_scenarios_load_with_the_documented_shape():
    assert set(scenario.names()) >= {"test1", "test2", "test3", "test4", "demo"}
    t1, t2, t3, t4, demo = (scenario.load(n) for n in ("test1", "test2", "test3", "test4", "demo"))
    assert 180 <= t1.duration_s <= 240 and t1.segments == t2.segments
    assert {w.kind for w in t1.gps.windows} >= {"degraded"}
    assert {w.kind for w in t2.gps.windows} == {"good"}
    assert 280 <= t3.duration_s <= 330 and t3.gps.windows == () and t3.magnetic.disturbances
    assert t3.gps_condition(100.0) == "absent"
    assert t4.gps_condition(60.0) == "good" and t4.gps_condition(200.0) == "absent"
    assert 80 <= demo.duration_s <= 100 and demo.gps_condition(20) == "good" and demo.gps_condition(70) == "absent"
    for sc in (t1, t2, t3, t4, demo):
        assert sc.imu.rate_hz == 100 and sc.compass.rate_hz == 10 and sc.gps.rate_hz == 1


def _demo_data():
    from importlib import resources
    return json.loads((resources.files("simulator") / "scenarios" / "demo.json").read_text())


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["walk"][1].update(speed_mps=-1), "walk[1].speed_mps: must be >= 0"),
    (lambda d: d["walk"][0].update(type="run"), "walk[0].type: must be one of"),
    (lambda d: d["walk"].clear(), "walk: needs at least one segment"),
    (lambda d: d.update(start=5), "start: must be a JSON object"),
    (lambda d: d["start"].pop("lat_deg"), "start.lat_deg: missing"),
    (lambda d: d["imu"].update(format="hex"), "imu.format: must be one of"),
    (lambda d: d["imu"].update(rate_hz=300, baud=9600), "do not fit in 9600 baud"),
    (lambda d: d["gps"]["windows"].append({"start_s": 10, "end_s": 20, "condition": "good"}), "windows overlap"),
    (lambda d: d["gps"]["windows"][0].update(end_s=-3), "gps.windows[0].end_s"),
    (lambda d: d.update(colour="red"), "unknown key(s) ['colour']"),
    (lambda d: d["magnetic"].update(declination_deg="east"), "magnetic.declination_deg: must be a finite number"),
    (lambda d: d["imu"].update(active=["mag_x", "mag_y", "mag_z"]), "imu.active"),
    (lambda d: d["imu"].update(active=5), "imu.active: must be a list of names"),
    (lambda d: d["walk"][1].update(duration_s=1e9), "walk[1].duration_s: must be <= 21600"),
    (lambda d: d["walk"][1].update(speed_mps=None), "walk[1].speed_mps: must be a finite number, got None"),
    (lambda d: d["walk"][1].update(rise_m=1.0), "walk[1]: unknown key(s) ['rise_m']"),
    (lambda d: d["walk"][0].pop("type"), "walk[0].type: missing"),
    (lambda d: d["gps"].update(blunders={"duration_s": [10, 3]}), "gps.blunders.duration_s: must be [low, high]"),
    (lambda d: d["gps"].update(good={"num_sats": [8.5, 11]}), "gps.good.num_sats[0]: must be an integer, got 8.5"),
    (lambda d: d["gps"].update(rate_hz=3), "gps.rate_hz: must be one of [1.0, 2.0, 4.0, 5.0, 10.0], got 3.0"),
    (lambda d: d["gps"].update(rate_hz=10, baud=19200), "gps: 10 Hz epochs do not fit in 19200 baud"),
    (lambda d: d["gps"].update(speed_tau_s=-1), "gps.speed_tau_s: must be >= 0.0"),
    (lambda d: d["imu"].update(accel_range_g=3), "imu.accel_range_g: must be one of [1.5, 2.0, 4.0, 6.0], got 3.0"),
    (lambda d: d["imu"].update(baud=1234), "imu.baud: must be one of [9600, 19200, 38400, 57600, 115200, 230400]"),
    (lambda d: d["compass"].update(rate_hz=40, baud=4800), "compass: 40 Hz sentences do not fit in 4800 baud"),
    (lambda d: d["start"].update(utc="noon"), "start.utc: not an ISO 8601 time: 'noon'"),
    (lambda d: d.update(gait={"step_hz": float("nan")}), "gait.step_hz: must be a finite number, got nan"),
    (lambda d: d["temperature"].update(tau_s=0), "temperature.tau_s: must be > 0.0, got 0"),
    (lambda d: d["magnetic"]["disturbances"][0].update(condition="good"), "magnetic.disturbances[0]: unknown key(s)"),
])
def test_bad_scenarios_name_the_field(tmp_path, mutate, needle):
    data = copy.deepcopy(_demo_data())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ScenarioError) as err:
        scenario.load(str(path))
    message = str(err.value)
    assert needle in message and "\n" not in message
    assert message.startswith("bad.json: ")


def test_unknown_name_and_bad_json(tmp_path):
    with pytest.raises(ScenarioError, match="unknown scenario 'nope' .shipped: demo"):
        scenario.load("nope")
    path = tmp_path / "broken.json"
    path.write_text('{"name": ')
    with pytest.raises(ScenarioError, match="broken.json: bad JSON at line 1"):
        scenario.load(str(path))
    with pytest.raises(ScenarioError, match="No such file"):
        scenario.load(str(tmp_path / "missing.json"))


def test_defaults_are_the_sections_own():
    sc = scenario.parse({"name": "x", "start": {"lat_deg": 10, "lon_deg": 20},
                         "walk": [{"type": "stairs", "duration_s": 5}], "gps": {"good": {"tau_s": 10}}})
    assert (sc.gait, sc.imu, sc.compass, sc.magnetic) == (scenario.Gait(), scenario.ImuSettings(),
                                                          scenario.CompassSettings(), scenario.Magnetic())
    assert sc.gps.degraded == scenario.DEGRADED_DEFAULT and sc.gps.good.tau_s == 10.0
    assert sc.gps.good.sigma_h_m == scenario.GOOD_DEFAULT.sigma_h_m != scenario.DEGRADED_DEFAULT.sigma_h_m
    assert sc.segments[0].speed_mps == scenario.SEGMENT_SPEED_MPS["stairs"] and sc.segments[0].rise_m == 0.0
    assert sc.utc == scenario.DEFAULT_UTC and sc.h_m == 0.0


def test_start_time_and_defaults():
    sc = scenario.parse({"name": "x", "start": {"lat_deg": 10, "lon_deg": 20, "utc": "2020-02-03T04:05:06.5Z"},
                         "walk": [{"type": "walk", "duration_s": 5}]})
    assert sc.start_ns == 1580702706_500000000
    assert sc.segments[0].speed_mps == 1.3 and sc.duration_s == 5
    assert sc.gps_condition(1.0) == "absent"


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_json = st.recursive(st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=False) | st.text(max_size=5),
                     lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
                     max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["walk", "start", "gps", "imu", "magnetic", "compass", "gait", "temperature", "duration_s",
                        "name"]), _json)
def test_any_value_in_any_section_is_accepted_or_a_scenario_error(section, value):
    data = copy.deepcopy(_demo_data())
    data[section] = value
    try:
        sc = scenario.parse(data)
    except ScenarioError as exc:
        assert "\n" not in str(exc)
    else:
        assert sc.duration_s > 0


def _leaf_paths(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaf_paths(v, path + (k,))
    elif isinstance(node, list) and node:
        for i, v in enumerate(node):
            yield from _leaf_paths(v, path + (i,))
    else:
        yield path


_LEAVES = sorted(_leaf_paths(_demo_data()), key=str)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(_LEAVES), _json)
def test_any_value_in_any_field_is_accepted_or_a_scenario_error(path, value):
    data = copy.deepcopy(_demo_data())
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    try:
        sc = scenario.parse(data)
    except ScenarioError as exc:
        assert "\n" not in str(exc)
    else:  # an accepted scenario runs
        sim = devices.simulate(sc, 1, duration_s=1.0)
        assert sim.imu.t_s.size > 0 and np.isfinite(sim.imu.f_b).all()


def test_the_documented_example_is_a_valid_scenario():
    import re
    from support import ROOT
    text = (ROOT / "docs" / "simulator.md").read_text()
    block = re.search(r"```json\n(.*?)```", text, re.S).group(1).replace('"description": "...",', "")
    sc = scenario.parse(json.loads(block))
    assert sc.duration_s == 60 and [s.kind for s in sc.segments] == ["stop", "walk", "walk", "stairs", "turn"]
