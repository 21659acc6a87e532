"""The devices' wire formats: per format its parser, its encoder and its transfer function (pure, no I/O).

One module per wire format; the readers (``services/*_reader``) and the
simulator both use them, so what a device sends is written down once:

- :mod:`devices.sparkfun_6dof`: SparkFun IMU 6DOF v4 frames (binary and
  ASCII), the 10-bit ADC counts and :class:`~devices.sparkfun_6dof.Calibration`
  (zero levels, ranges, axis mapping: counts <-> SI in the body frame);
- :mod:`devices.os5000`: OceanServer OS5000 ``$C`` sentences, device units
  and axes <-> the bus's;
- :mod:`devices.nmea`: NMEA-0183 sentences -> checked sentences -> one fix per
  receiver epoch;
- :mod:`devices.sentences`: what NMEA and the OS5000 share, the ``$...*hh``
  CR LF framing and its XOR checksum;
- :mod:`devices.constants`: standard gravity (the devices' unit of
  acceleration) and the 8N1 byte.

Units: SI on the bus side of every transfer function (``_mps2``, ``_radps``,
``_ut``), the device's own units (counts, volts, g, milligauss, knots) on the
wire side; body frame x forward, y right, z down. docs/devices.md has the API
per format.
"""
