"""One realistic example of every message type (used by docs/bus.md and the tests).

    python -m bus_schema.examples      prints each example as JSON and its msgpack size
"""

from __future__ import annotations

import json

from .codec import encode, to_dict
from .messages import (AidReport, Alert, AlertCommand, CompassSample, DeviceInfo, GpsFix, Health, ImuSample, Message,
                       NavState, RawChunk, Truth)

T0 = 1_765_650_000_000_000_000
H = dict(v=1, unit="unit1", seq=1042)

EXAMPLES: dict[str, Message] = {
    "ImuSample": ImuSample(**H, src="imu-reader-3fa2c1", t_ns=T0, t_rx_ns=T0 + 2_140_000, count=1042,
                           accel_mps2=[0.193, -0.215, -9.791], gyro_radps=[0.0279, -0.0140, 0.0558],
                           mag_ut=[19.4, -2.3, 43.9], raw=[494, 496, 509, 496, 480, 756, 540, 460, 528],
                           temp_c=None),
    "CompassSample": CompassSample(**H, src="compass-reader-77b0e9", t_ns=T0 + 3_000_000,
                                   t_rx_ns=T0 + 42_000_000, heading_deg=212.4, true_north=False, pitch_deg=2.5,
                                   roll_deg=-14.0, temp_c=28.4, mag_ut=None,
                                   accel_mps2=[0.441, -2.403, 9.581]),
    "GpsFix": GpsFix(**H, src="gps-reader-0c11d4", t_ns=T0 + 5_000_000, t_rx_ns=T0 + 412_000_000,
                     t_utc_ns=T0 + 5_000_000, fix=1, lat_deg=52.0792, lon_deg=4.9536, alt_msl_m=3.2,
                     geoid_sep_m=43.4, num_sats=8, hdop=1.1, speed_mps=1.32, course_deg=87.5,
                     pos_std_m=[2.8, 2.1, 5.3], sentences=["GGA", "RMC", "GSA", "GST"]),
    "RawChunk": RawChunk(**H, src="compass-reader-77b0e9", t_ns=T0 + 42_000_000, t_rx_ns=T0 + 42_000_000,
                         device="compass",
                         data=b"$C212.4P2.5R-14.0T28.4Mx107977.90My-79422.00Mz173.27Ax0.045Ay-0.245Az0.977*3A\r\n"),
    "NavState": NavState(**H, src="fusion-9d0e4a", t_ns=T0 + 100_000_000, source="fused", mode="gps",
                         aiding=["gps_pos", "gps_vel", "heading", "pedestrian"], lat_deg=52.07921, lon_deg=4.95361,
                         h_m=46.6, vel_ned_mps=[0.05, 1.31, -0.01], roll_deg=-1.2, pitch_deg=3.4, yaw_deg=87.9,
                         pos_std_ned_m=[1.9, 1.7, 3.1], vel_std_ned_mps=[0.08, 0.08, 0.05],
                         att_std_deg=[0.6, 0.6, 2.4], gyro_bias_radps=[0.0011, -0.0004, 0.0021],
                         accel_bias_mps2=[0.04, -0.02, 0.07], dist_m=153.2),
    "AidReport": AidReport(**H, src="fusion-9d0e4a", t_ns=T0 + 5_000_000, aid="gps_pos",
                           observation=[52.0792, 4.9536, 46.6], innovation=[1.2, -0.8, 2.0],
                           innovation_var=[11.6, 9.3, 37.1], test_ratio=0.19, rejected=False, fused=True),
    "Health": Health(**H, src="imu-reader-3fa2c1", t_ns=T0 + 1_000_000_000, service="imu-reader", status="ok",
                     detail="reading /dev/ttyUSB0",
                     counters={"frames_ok": 10421, "frames_bad": 3, "frames_bad_framing": 3, "bytes": 229328,
                               "reconnects": 0, "dropped": 1},
                     rates_hz={"frames_ok": 100.02}),
    "DeviceInfo": DeviceInfo(**H, src="imu-reader-3fa2c1", t_ns=T0 + 10_000_000_000, device="imu",
                             model="sparkfun-imu-6dof-v4", port="/dev/ttyUSB0", baud=115200, gpsd=None,
                             format="binary", calibration="/etc/d2s2/imu.json", channels=["mag", "accel", "gyro"],
                             accel_range_g=1.5, mag_units=None, true_north=None),
    "Alert": Alert(**H, src="pass-monitor-51c3e0", t_ns=T0 + 30_000_000_000, kind="alarm",
                   reason="no motion for 30 s", lat_deg=52.07921, lon_deg=4.95361, h_m=46.6),
    "AlertCommand": AlertCommand(**H, src="bft-a1b2c3", t_ns=T0 + 95_000_000_000, command="clear",
                                 reason="cleared by the incident commander"),
    "Truth": Truth(**H, src="device-sim-5e21aa", t_ns=T0, lat_deg=52.07920, lon_deg=4.95360, h_m=46.5,
                   vel_ned_mps=[0.0, 1.3, 0.0], roll_deg=0.8, pitch_deg=2.9, yaw_deg=88.1, dist_m=152.9,
                   gps="good", blunder=False, mag_disturbed=False),
}


def as_json(msg: Message) -> str:
    plain = to_dict(msg)
    if isinstance(plain.get("data"), (bytes, str)):
        plain["data"] = "<bytes: " + repr(msg.data) + ">"
    return json.dumps(plain, indent=None)


def main() -> None:
    for name, msg in EXAMPLES.items():
        print(f"{name} ({len(encode(msg))} bytes msgpack)")
        print(as_json(msg))
        print()


if __name__ == "__main__":
    main()
