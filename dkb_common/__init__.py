"""dkb core: boundary math, range fields and (later) messages; imports no transport."""

from dkb_common.dkb_math import (
    bearing_angles,
    boundary,
    command_velocity,
    eta,
    project,
    servo_reference,
)
from dkb_common.field import RangeField, Segment
from dkb_common.params import DKBParams

__all__ = [
    "DKBParams",
    "RangeField",
    "Segment",
    "bearing_angles",
    "boundary",
    "command_velocity",
    "eta",
    "project",
    "servo_reference",
]
