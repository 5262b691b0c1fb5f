"""firmware_bridge: the real-time MAVLink companion loop and a MAVLink SITL vehicle.

* :mod:`firmware_bridge.mavlink_io` -- links (pymavlink URLs), NED/FRD frames,
  the thrust map, parameters and modes, MAVLink 2 signing (with the guard
  against pymavlink 2.4.50's timestamp-before-signature check): the facade of
  :mod:`firmware_bridge.wire`, one small module per concern (its docstring
  maps each name to its module);
* :mod:`firmware_bridge.safety` -- validation, staleness, the fallback ladder,
  setpoint limits, geofence, watchdog, the pre-arm parameter check;
* :mod:`firmware_bridge.companion` -- the loop (``se23gen fly``,
  ``python -m firmware_bridge``) and the face of a flight: ``FlyConfig``,
  ``Companion``, ``run_fly`` and the names below, re-exported; behind it, one
  module per concern:

  * :mod:`~firmware_bridge.fly_config` -- the flight's options and their checks;
  * :mod:`~firmware_bridge.autopilot` -- the autopilot as heard (HEARTBEAT,
    parameters, landed state) and the commands sent to it;
  * :mod:`~firmware_bridge.pose_input` -- pose messages to validated samples;
  * :mod:`~firmware_bridge.estimator` -- the state predicted between samples;
  * :mod:`~firmware_bridge.mission` -- a flight's references and controllers
    (take-off, hover, track, land) and its pre-flight set-up;
  * :mod:`~firmware_bridge.engagement` -- the state machine, a table of
    per-state handlers (heartbeat, parameters, pose, mode, arming, flight,
    touchdown, disarming, failsafe landing, override);
  * :mod:`~firmware_bridge.flight` -- one flying cycle and its guards;
  * :mod:`~firmware_bridge.flight_log` -- the per-cycle log, the summary and
    the exit report;

* :mod:`firmware_bridge.sitl` -- the SITL (``se23gen sitl``): an autopilot
  (PX4 or ArduCopter profile) around the simulator's one vehicle
  (:mod:`se23gen.sim.vehicle`), and the lockstep driver;
* :mod:`firmware_bridge.harness` -- deterministic in-process flights (SITL and
  companion on one manual clock) with fault injection.

The bridge uses the ``se23gen`` package (reference, controllers or the
generated C runtime, the simulator plant, the SO(3) exponential of
:mod:`se23gen.lie`); ``se23gen`` imports the bridge only from its CLI's ``fly``
and ``sitl`` handlers, lazily.  Importing the bridge does not load CasADi.
"""
