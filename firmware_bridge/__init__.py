"""firmware_bridge: the real-time MAVLink companion loop and a MAVLink SITL vehicle.

* :mod:`firmware_bridge.mavlink_io` -- links (pymavlink URLs), NED/FRD frames,
  the thrust map, parameters and modes, MAVLink 2 signing (with the guard
  against pymavlink 2.4.50's timestamp-before-signature check);
* :mod:`firmware_bridge.safety` -- validation, staleness, the fallback ladder,
  setpoint limits, geofence, watchdog, the pre-arm parameter check;
* :mod:`firmware_bridge.companion` -- the loop (``se23gen fly``,
  ``python -m firmware_bridge``);
* :mod:`firmware_bridge.sitl` -- the SITL (``se23gen sitl``): an autopilot
  (PX4 or ArduCopter profile) around the simulator's one vehicle
  (:mod:`se23gen.sim.vehicle`), and the lockstep driver.

The bridge uses the ``se23gen`` package (reference, controllers or the
generated C runtime, the simulator plant); ``se23gen`` imports the bridge only
from its CLI's ``fly`` and ``sitl`` handlers, lazily.
"""
