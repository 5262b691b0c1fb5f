"""The MAVLink dialect and the ids the bridge speaks with.

pymavlink 2.4.50, MAVLink 2, the ``common`` dialect: every other module of
:mod:`firmware_bridge.wire` takes ``mavlink`` (the dialect module: message
classes, enums, ``MAVLink``, ``MAVError``) from here, so the protocol is
chosen once, before pymavlink is first imported.

Ids: autopilot 1/1, companion 1/191 (``MAV_COMP_ID_ONBOARD_COMPUTER``),
ground station 255/190.
"""

from __future__ import annotations

import os

# MAVLink 2 before pymavlink is imported: mavutil picks the wire protocol from the
# environment, and a mavfile seeing a v2 frame under v1 would re-create its
# MAVLink object (dropping our signing set-up).
os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # noqa: E402

DIALECT = "common"
mavutil.set_dialect(DIALECT)
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

AUTOPILOT_SYSID = 1
AUTOPILOT_COMPID = mavlink.MAV_COMP_ID_AUTOPILOT1  # 1
COMPANION_SYSID = 1
COMPANION_COMPID = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
GCS_SYSID = 255
GCS_COMPID = mavlink.MAV_COMP_ID_MISSIONPLANNER  # 190
