"""What a ground-station client of the service does on its link (the pilot and joystick bridges).

Kept free of the controller's imports (CasADi, the model), so that a joystick
bridge starts in a fraction of a second.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

from minmpc.proto import mavlink_minmpc as mav
from minmpc.proto.link import LinkTimeout, MavlinkUdp

log = logging.getLogger(__name__)


class ArmingRefused(RuntimeError):
    """The vehicle answered the arm command with a MAV_RESULT other than ACCEPTED."""


def send_gcs_heartbeat(link: MavlinkUdp) -> None:
    """HEARTBEAT as a ground station (MAV_TYPE_GCS), as QGroundControl sends at 1 Hz."""
    link.send(link.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE))


def arm_vehicle(link: MavlinkUdp, target_system: int, timeout_s: float = 5.0,
                stopped: Callable[[], bool] = lambda: False) -> None:
    """Send MAV_CMD_COMPONENT_ARM_DISARM (param1 = 1) every 0.3 s until the vehicle acknowledges it.

    Raises :class:`ArmingRefused` on a refusal, :class:`LinkTimeout` after ``timeout_s``
    without an acknowledgement (or when ``stopped()`` turns true first).
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stopped():
        send_gcs_heartbeat(link)
        link.send(link.mav.command_long_encode(target_system, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                               1, 0, 0, 0, 0, 0, 0))
        ack = link.recv(0.3, ("COMMAND_ACK",))
        if ack is not None and ack.command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if ack.result == mav.MAV_RESULT_ACCEPTED:
                log.info("vehicle armed")
                return
            raise ArmingRefused(f"arming refused (MAV_RESULT {ack.result})")
    raise LinkTimeout(f"no COMMAND_ACK for arming from {link.url} within {timeout_s:g} s")
