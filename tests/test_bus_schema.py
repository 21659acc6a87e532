"""bus_schema: round trips of every message type, named validation errors, keys, JSON Schemas."""

from __future__ import annotations

import math

import jsonschema
import msgpack
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import bus_schema as bs
from bus_schema import keys

finite = st.floats(allow_nan=False, allow_infinity=False, width=64, min_value=-1e9, max_value=1e9)
vec3 = st.lists(finite, min_size=3, max_size=3)
ints = st.integers(min_value=0, max_value=2**62)
text = st.text(min_size=1, max_size=12)
header = dict(v=st.just(1), unit=text, src=text, seq=ints, t_ns=ints)


def opt(strategy):
    return st.none() | strategy


STRATEGIES = {
    bs.ImuSample: st.builds(bs.ImuSample, **header, t_rx_ns=ints, count=st.integers(0, 65535), accel_mps2=vec3,
                            gyro_radps=vec3, mag_ut=opt(vec3), raw=opt(st.lists(st.integers(0, 1023), max_size=9)),
                            temp_c=opt(finite)),
    bs.CompassSample: st.builds(bs.CompassSample, **header, t_rx_ns=ints, heading_deg=opt(finite),
                                true_north=st.booleans(), pitch_deg=opt(finite), roll_deg=opt(finite),
                                temp_c=opt(finite), mag_ut=opt(vec3), accel_mps2=opt(vec3)),
    bs.GpsFix: st.builds(bs.GpsFix, **header, t_rx_ns=ints, t_utc_ns=opt(ints), fix=st.integers(0, 9),
                         lat_deg=opt(st.floats(-90, 90)), lon_deg=opt(st.floats(-180, 180)), alt_msl_m=opt(finite),
                         geoid_sep_m=opt(finite), num_sats=opt(st.integers(0, 64)), hdop=opt(finite),
                         speed_mps=opt(finite), course_deg=opt(finite), pos_std_m=opt(vec3),
                         sentences=st.lists(st.sampled_from(["GGA", "RMC", "GSA", "GST", "VTG"]))),
    bs.RawChunk: st.builds(bs.RawChunk, **header, t_rx_ns=ints, device=st.sampled_from(["imu", "compass", "gps"]),
                           data=st.binary(max_size=256)),
    bs.NavState: st.builds(bs.NavState, **header, source=st.sampled_from(["fused", "ins"]),
                           mode=st.sampled_from(["initializing", "gps", "dead_reckoning", "stationary"]),
                           aiding=st.lists(text, max_size=4), lat_deg=opt(st.floats(-90, 90)),
                           lon_deg=opt(st.floats(-180, 180)), h_m=opt(finite), vel_ned_mps=vec3, roll_deg=finite,
                           pitch_deg=finite, yaw_deg=finite, pos_std_ned_m=vec3, vel_std_ned_mps=vec3,
                           att_std_deg=vec3, gyro_bias_radps=vec3, accel_bias_mps2=vec3, dist_m=finite),
    bs.AidReport: st.builds(bs.AidReport, **header, aid=text, observation=st.lists(finite, max_size=3),
                            innovation=st.lists(finite, max_size=3), innovation_var=st.lists(finite, max_size=3),
                            test_ratio=finite, rejected=st.booleans(), fused=st.booleans()),
    bs.Health: st.builds(bs.Health, **header, service=text, status=st.sampled_from(["ok", "degraded", "error"]),
                         detail=st.text(max_size=30), counters=st.dictionaries(text, ints, max_size=5),
                         rates_hz=st.dictionaries(text, finite, max_size=3)),
    bs.DeviceInfo: st.builds(bs.DeviceInfo, **header, device=st.sampled_from(["imu", "compass", "gps"]), model=text,
                             port=opt(text), baud=opt(st.integers(1, 4_000_000)), gpsd=opt(text),
                             format=opt(st.sampled_from(["binary", "ascii"])), calibration=opt(text),
                             channels=opt(st.lists(st.sampled_from(["mag", "accel", "gyro"]), max_size=3)),
                             accel_range_g=opt(st.sampled_from([1.5, 2.0, 4.0, 6.0])),
                             mag_units=opt(st.sampled_from(["mG", "none"])), true_north=opt(st.booleans())),
    bs.Alert: st.builds(bs.Alert, **header, kind=st.sampled_from(["pre_alarm", "alarm", "manual", "cleared"]),
                        reason=st.text(max_size=40), lat_deg=opt(st.floats(-90, 90)),
                        lon_deg=opt(st.floats(-180, 180)), h_m=opt(finite)),
    bs.AlertCommand: st.builds(bs.AlertCommand, **header, command=st.sampled_from(["clear", "manual"]),
                               reason=st.text(max_size=40)),
    bs.Truth: st.builds(bs.Truth, **header, lat_deg=st.floats(-90, 90), lon_deg=st.floats(-180, 180), h_m=finite,
                        vel_ned_mps=vec3, roll_deg=finite, pitch_deg=finite, yaw_deg=finite, dist_m=finite,
                        gps=st.sampled_from(["good", "degraded", "absent"]), blunder=st.booleans(),
                        mag_disturbed=st.booleans()),
}


def test_every_type_has_a_strategy():
    assert set(STRATEGIES) == set(bs.MESSAGE_TYPES.values())


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.TYPE_NAME)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_round_trip(cls, data):
    msg = data.draw(STRATEGIES[cls])
    wire = bs.encode(msg)
    assert bs.decode(cls, wire) == msg
    plain = msgpack.unpackb(wire, raw=False)
    # msgpack map with string keys, no extension types; and it matches the JSON Schema.
    assert isinstance(plain, dict) and all(isinstance(k, str) for k in plain)
    assert plain["v"] == 1
    if cls is not bs.RawChunk:  # bytes have no JSON form; their schema says base64 string
        jsonschema.validate(plain, bs.json_schema(cls))


def _example():
    return bs.ImuSample(v=1, unit="unit1", src="imu-reader-1a2b3c", seq=7, t_ns=1, t_rx_ns=2, count=3,
                        accel_mps2=[0.0, 0.0, -9.8], gyro_radps=[0.0, 0.0, 0.0], mag_ut=None, raw=None, temp_c=None)


def _mutated(change):
    plain = msgpack.unpackb(bs.encode(_example()))
    change(plain)
    return msgpack.packb(plain)


@pytest.mark.parametrize("change, field, words", [
    (lambda m: m.pop("count"), "count", "missing"),
    (lambda m: m.update(seq="seven"), "seq", "Expected `int`"),
    (lambda m: m.update(accel_mps2=[1.0, 2.0]), "accel_mps2", "length"),
    (lambda m: m.update(gyro_radps=[1.0, 2.0, 3.0, 4.0]), "gyro_radps", "length"),
    (lambda m: m.update(temp_c=math.nan), "temp_c", "non-finite"),
    (lambda m: m.update(accel_mps2=[0.0, math.inf, 1.0]), "accel_mps2", "non-finite"),
    (lambda m: m.update(v=2), "v", "unknown schema version 2"),
    (lambda m: m.pop("v"), "v", "missing schema version"),
    (lambda m: m.update(count=70000), "count", "<= 65535"),
    (lambda m: m.update(mag_ut="north"), "mag_ut", "Expected"),
])
def test_malformed_message_names_the_field(change, field, words):
    with pytest.raises(bs.MessageError) as info:
        bs.decode(bs.ImuSample, _mutated(change))
    assert info.value.field == field
    assert words in str(info.value)


@pytest.mark.parametrize("junk", [b"", b"\xc1", b"\x93\x01\x02\x03", b"hello world", b"\x81\xa1v"])
def test_bytes_that_are_not_a_message(junk):
    with pytest.raises(bs.MessageError):
        bs.decode(bs.NavState, junk)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200))
def test_decode_raises_only_message_error(junk):
    try:
        bs.decode(bs.GpsFix, junk)
    except bs.MessageError:
        pass


# one garbled payload nested deeper than the decoder recurses: an array of arrays, a map whose one
# value is a map ..., and the same inside a message's own field
_DEEP = [b"\x91" * 200_000 + b"\xc0", b"\x81\xa1a" * 100_000 + b"\xc0",
         b"\x82\xa1v\x01\xa3seq" + b"\x91" * 200_000 + b"\xc0"]


@pytest.mark.parametrize("junk", _DEEP, ids=["arrays", "maps", "in-a-field"])
@pytest.mark.parametrize("cls", sorted(bs.MESSAGE_TYPES.values(), key=lambda c: c.TYPE_NAME),
                         ids=lambda c: c.TYPE_NAME)
def test_a_payload_nested_too_deep_is_a_message_error(cls, junk):
    with pytest.raises(bs.MessageError):
        bs.decode(cls, junk)
    with pytest.raises(bs.MessageError):
        bs.codec.decode_fast(cls, junk)


def test_unknown_fields_are_ignored_for_forward_compatibility():
    wire = _mutated(lambda m: m.update(extra_field_from_the_future=1))
    assert bs.decode(bs.ImuSample, wire) == _example()


def test_nil_is_kept_not_defaulted():
    plain = msgpack.unpackb(bs.encode(_example()))
    assert plain["mag_ut"] is None and plain["temp_c"] is None


def test_json_schema_names_type_and_required_fields():
    for name, cls in bs.MESSAGE_TYPES.items():
        schema = bs.json_schema(cls)
        assert schema["title"] == name
        assert {"v", "unit", "src", "seq", "t_ns"} <= set(schema["required"])
        jsonschema.Draft202012Validator.check_schema(schema)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"v": 1}, bs.json_schema(bs.GpsFix))


KEY_CASES = [
    (keys.sensor("d2s2", "unit1", "imu"), "sensor", "imu", bs.ImuSample),
    (keys.sensor("d2s2", "u7", "gps"), "sensor", "gps", bs.GpsFix),
    (keys.raw("d2s2", "unit1", "compass"), "raw", "compass", bs.RawChunk),
    (keys.nav("team/red", "unit1", "fused"), "nav", "fused", bs.NavState),
    (keys.nav("d2s2", "unit1", "ins"), "nav", "ins", bs.NavState),
    (keys.aid("d2s2", "unit1", "gps_pos"), "aid", "gps_pos", bs.AidReport),
    (keys.nav_last("d2s2", "unit1"), "nav_last", None, None),
    (keys.health("d2s2", "unit1", "imu-reader"), "health", "imu-reader", bs.Health),
    (keys.device("d2s2", "unit1", "compass"), "device", "compass", bs.DeviceInfo),
    (keys.alive("d2s2", "unit1", "fusion"), "alive", "fusion", None),
    (keys.truth("d2s2", "unit1"), "truth", None, bs.Truth),
]


@pytest.mark.parametrize("key, kind, name, cls", KEY_CASES)
def test_keys_round_trip(key, kind, name, cls):
    parsed = keys.parse(key)
    assert (parsed.kind, parsed.name, parsed.message_type) == (kind, name, cls)
    assert keys.build(parsed) == key
    assert keys.parse(parsed.with_unit("other")).unit == "other"


def test_key_layout_is_the_contract():
    assert keys.sensor("d2s2", "unit1", "imu") == "d2s2/unit1/sensor/imu"
    assert keys.aid("d2s2", "unit1", "compass") == "d2s2/unit1/nav/aid/compass"
    assert keys.team("d2s2", "nav/fused") == "d2s2/*/nav/fused"


@pytest.mark.parametrize("bad", ["d2s2/unit1/sensor/lidar", "d2s2/unit1/device/lidar", "d2s2/unit1", "unit1/nav/fused",
                                 "d2s2//nav/fused"])
def test_keys_outside_the_contract_are_refused(bad):
    with pytest.raises(ValueError):
        keys.parse(bad)


@pytest.mark.parametrize("unit", ["", "a/b", "a*", "x y"])
def test_bad_unit_names_are_refused(unit):
    with pytest.raises(ValueError):
        keys.sensor("d2s2", unit, "imu")


def test_msgspec_encoding_is_plain_msgpack():
    """Third parties with a plain msgpack library read and write the same bytes."""
    msg = _example()
    assert msgpack.packb(msgspec.to_builtins(msg)) == bs.encode(msg)


def test_docs_examples_decode():
    """docs/bus.md shows an example of every type; each one is a valid message."""
    import json
    import re

    from bus_schema.examples import EXAMPLES, as_json
    from support import ROOT

    text = (ROOT / "docs" / "bus.md").read_text()
    blocks = re.findall(r"### (\w+)\n.*?```json\n(.*?)\n```", text, re.S)
    assert {name for name, _ in blocks} == set(bs.MESSAGE_TYPES)
    for name, body in blocks:
        assert body == as_json(EXAMPLES[name])
        plain = json.loads(body)
        if name == "RawChunk":
            plain["data"] = EXAMPLES[name].data
        assert bs.decode(bs.MESSAGE_TYPES[name], msgpack.packb(plain)) == EXAMPLES[name]


def test_an_older_version_with_an_upgrader_still_decodes(monkeypatch):
    """The mechanism a v2 will use to keep decoding v1: a registered upgrader."""
    from bus_schema import codec

    old = msgpack.unpackb(bs.encode(_example()))
    old["v"] = 0
    old["accel_g"] = [0.0, 0.0, -1.0]  # pretend v0 sent g instead of m/s^2
    del old["accel_mps2"]
    wire = msgpack.packb(old)
    with pytest.raises(bs.MessageError, match="unknown schema version 0"):
        bs.decode(bs.ImuSample, wire)

    def upgrade(m):
        m = dict(m, v=1, accel_mps2=[a * 9.8 for a in m.pop("accel_g")])
        return m

    monkeypatch.setitem(codec.UPGRADERS, ("ImuSample", 0), upgrade)
    assert bs.decode(bs.ImuSample, wire).accel_mps2 == [0.0, 0.0, -9.8]


# -- decode_fast: the same acceptance as decode, the checks made by msgspec --------------------------------------

def _spoil(plain: dict, name: str, how: str):
    """``plain`` with field ``name`` (a float or a float list) made NaN, infinite or a wrong version."""
    bad = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}[how]
    value = plain[name]
    if isinstance(value, list) and value:
        plain[name] = [bad, *value[1:]]
    elif isinstance(value, dict) and value:
        plain[name] = {k: bad for k in value}
    elif isinstance(value, float):
        plain[name] = bad
    return plain


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.TYPE_NAME)
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_decode_fast_accepts_and_refuses_what_decode_does(cls, data):
    from bus_schema import codec

    msg = data.draw(STRATEGIES[cls])
    plain = msgpack.unpackb(bs.encode(msg), raw=False)
    fast = codec.decode_fast(cls, bs.encode(msg))
    assert isinstance(fast, cls) and bs.encode(fast) == bs.encode(msg) and bs.to_dict(fast) == bs.to_dict(msg)
    floats = [f.name for f in msgspec.structs.fields(cls) if "float" in repr(f.type)]
    spoilt = dict(plain)
    if floats:
        spoilt = _spoil(spoilt, data.draw(st.sampled_from(floats)), data.draw(st.sampled_from(["nan", "inf", "-inf"])))
    if data.draw(st.booleans()):
        spoilt["v"] = data.draw(st.sampled_from([0, 2, "1", None]))
    wire = msgpack.packb(spoilt)
    outcomes = []
    for decode in (bs.decode, codec.decode_fast):
        try:
            outcomes.append(("ok", bs.to_dict(decode(cls, wire))))
        except bs.MessageError as exc:
            outcomes.append(("error", str(exc)))
    assert outcomes[0] == outcomes[1]


def test_decode_fast_names_the_field_as_decode_does():
    from bus_schema import codec

    wire = _mutated(lambda m: m.update(accel_mps2=[0.0, math.nan, 1.0]))
    with pytest.raises(bs.MessageError, match="non-finite") as info:
        codec.decode_fast(bs.ImuSample, wire)
    assert info.value.field == "accel_mps2"
