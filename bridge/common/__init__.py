"""The floor: what both ends of a link must agree on, shared by the daemon and the simulator.

The simulator (sim/) imports these modules and controller/, never the
daemon's own (bridge/*.py, bridge/transports/); tests/bridge/test_layering.py
checks that.  Nothing here imports the daemon, and each bus library
(pymavlink's mavutil, cantools, python-can, zenoh) is imported on first use.

- ``errors``: the one exception tree (``BridgeError`` and its children).
- ``config``: the TOML schema engine (``Section``, ``Key``, ``validate``,
  ``load``), the shipped data folder, and the ``[controller]`` and
  ``[actuators]`` sections both programs read.
- ``clock``: mission time on the monotonic clock, with a speedup.
- ``mavlink_codec``: the MAVLink dialect, how depth, thrust and ballast are
  encoded, connections, signing, datagram decoding.
- ``ardusub``: what an ArduSub autopilot's modes, parameters, streams and
  STATUSTEXTs are.
- ``dbc``: the CAN database: the ``[can]`` section, the frame mapping, the
  encoder and the receive checks.
- ``can_bus``: a CAN bus opened with a deadline, its threads, reconnection.
- ``zenoh_config``: the Zenoh key space, the shore command format, session
  configs and their security checks.
- ``ratelog``: warnings an outsider can provoke, at a bounded rate.
- ``counters``: counts by name.
- ``plotting``: the one panel plot of a run (depth-watch and the simulator).
"""
