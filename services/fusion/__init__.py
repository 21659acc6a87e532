"""Strapdown INS and error-state EKF for a chest-worn unit (docs/fusion.md).

Notation, used by every module of the package (after pyins):

Frames
    ``i`` inertial, ``e`` Earth-fixed (WGS-84), ``n`` local navigation frame
    NED (north, east, down), ``b`` body: x forward, y right, z down.
Vectors
    ``vec_a`` is resolved in frame ``a``: ``f_b`` specific force in the body
    frame (at rest and level ``[0, 0, -g]``), ``v_n`` velocity in NED,
    ``g_n`` gravity in NED.
Rates
    ``omega_ab_c`` is the rate of frame ``b`` relative to ``a``, resolved in
    ``c``: ``omega_ib_b`` (what the gyros measure), ``omega_ie_n`` (Earth
    rate), ``omega_en_n`` (transport rate), ``omega_nb_b``.
Rotations
    ``C_ab`` rotates a vector from ``b`` into ``a``, so inner letters cancel:
    ``f_n = C_nb @ f_b``. The attitude is the quaternion ``q_nb`` (Hamilton,
    scalar first); roll, pitch and yaw are ZYX Euler angles of ``C_nb``.
Errors
    Every error state is "estimate minus truth"; the attitude error ``phi``
    (NED, rad) gives ``C_nb_hat = (I - [phi x]) C_nb`` (:mod:`.state`).
Units
    SI and radians inside the package; degrees only at the edges (the bus
    messages, the command line, fields named ``_deg``). Latitude and longitude
    are radians and the height ``h`` is ellipsoidal metres unless named
    ``_deg``. Names carry their unit: ``_m``, ``_mps``, ``_mps2``, ``_rad``,
    ``_radps``, ``_s``, ``_ns``, ``_ut`` (e.g. ``FusionConfig.sigma_bg0_radps``).
    Vectors are NumPy arrays of shape (3,) and rotations (3, 3) unless said
    otherwise (the per-sample strapdown works on plain floats).
"""
