"""Device simulator (``device-sim``): scenarios, truth trajectories, device error models, byte emitters.

Modules (pure unless noted):

- :mod:`simulator.scenario` - scenario files (JSON) and their validation;
- :mod:`simulator.truth` - truth trajectory of a chest-worn unit and its ideal IMU output (WGS-84);
- :mod:`simulator.reference_ins` - a reference strapdown integrator that checks the ideal IMU output;
- :mod:`simulator.devices` - IMU, compass and GPS error models, the devices' byte streams;
- :mod:`simulator.emitters` - byte-exact 6DOF v4, OS5000 and NMEA output;
- :mod:`simulator.batch` - batch mode: an MCAP of sensor messages plus truth (``write_batch``);
- :mod:`simulator.realtime` - real-time mode on pseudo-terminals (I/O);
- :mod:`simulator.cli` - the ``device-sim`` command.

Notation as in services/fusion: ``vec_a`` is resolved in frame ``a``; ``C_ab``
rotates ``b`` into ``a``; frames ``n`` (NED), ``b`` (body x forward, y right,
z down); ``omega_ab_c`` is the rate of ``b`` relative to ``a`` resolved in
``c``. SI and radians inside; degrees only at the edges with ``_deg`` names.
Scenario time ``t_s`` starts at 0; the CIM clock is ``start_ns + t_s * 1e9``.
"""
