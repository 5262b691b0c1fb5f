"""firmware_bridge.wire: the bridge's MAVLink boundary, one small module per concern.

Import these names through the facade :mod:`firmware_bridge.mavlink_io`
(``import firmware_bridge.mavlink_io as mio``), whose docstring maps every
name to its module.  Here, in the order they build on each other:

* :mod:`.dialect` -- pymavlink's ``common`` dialect as MAVLink 2, the ids;
* :mod:`.clock` -- the monotonic and the manual (lockstep) clock;
* :mod:`.frames` -- NED/FRD <-> the world/FLU frames of docs/CONVENTIONS.md,
  quaternions (the only place in the project that converts);
* :mod:`.thrust`, :mod:`.params`, :mod:`.modes` -- the thrust map, parameter
  encodings, PX4 and ArduCopter flight modes;
* :mod:`.signing` -- keys, persisted timestamps, a link's signing config;
  :mod:`.signing_guard` -- signing installed on pymavlink with the guard
  against 2.4.50's lockout;
* :mod:`.parser` -- the robust frame parser and its failure counts;
* :mod:`.transports` -- UDP, TCP / serial (non-blocking, bounded queue), memory;
* :mod:`.urls` -- link URLs checked; :mod:`.link` -- the ``Link`` itself,
  ``open_link``, ``memory_link_pair``, frame builders.
"""
