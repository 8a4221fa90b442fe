"""What the ground-station link hands the control loop (:meth:`minmpc.service.gcs.GroundStationLink.poll`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Union

from minmpc.layout import StickInput

__all__ = ["ArmEvent", "GcsEvent", "ManualInputEvent", "ParamChangedEvent"]


@dataclass(frozen=True)
class ManualInputEvent:
    """Accepted pilot input; ``source`` is ``"manual_control"`` or ``"rc_override"``."""

    sticks: StickInput
    source: str


@dataclass(frozen=True)
class ArmEvent:
    """MAV_CMD_COMPONENT_ARM_DISARM was accepted (the loop decides what arming means)."""

    armed: bool


@dataclass(frozen=True)
class ParamChangedEvent:
    """A PARAM_SET changed a parameter (already stored in the :class:`ParamTable`)."""

    name: str
    value: float | int


GcsEvent = Union[ManualInputEvent, ArmEvent, ParamChangedEvent]
