"""Facts every device format uses.

- :data:`STANDARD_GRAVITY_MPS2`: the devices report acceleration in g (the
  OS5000's ``A`` fields, the 6DOF v4's sensitivity in V/g);
- :data:`BITS_PER_BYTE`: a byte on an 8N1 serial line is 10 bits (start,
  8 data, stop), which sets a frame's transmission time.
"""

STANDARD_GRAVITY_MPS2 = 9.80665  # 1 g (CGPM 1901), the unit of the devices' accelerations
BITS_PER_BYTE = 10  # 8N1: start bit, 8 data bits, stop bit
