"""depth-bridge, the daemon, and depth-watch, its shore tool.

- ``bridge.common``: the floor both ends of a link share with the simulator
  (errors, config schema, clock, the MAVLink, CAN and Zenoh formats);
- ``bridge.transports``: the buses the loop talks to, one module each, built
  from the ``BACKENDS`` table;
- the daemon's own modules: ``cli`` (the command), ``daemon`` (the loop),
  ``daemon_config`` (its sections and checks), ``depth`` (the sample
  validator), ``failsafe``, ``setpoint``, ``params`` (the MAVLink parameter
  table), ``flightlog``, ``trace``, ``logfile``, ``instance_lock``,
  ``sd_notify``; and ``watch`` (depth-watch).
"""
