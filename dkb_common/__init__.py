"""dkb core: boundary math, range fields and (later) messages; imports no transport."""

from dkb_common.core.dkb_math import (
    admissible_velocity,
    bearing_angles,
    boundary,
    command_velocity,
    eta,
    project,
    servo_reference,
)
from dkb_common.core.field import Coverage, RangeField, Segment
from dkb_common.core.params import DKBParams

__all__ = [
    "Coverage",
    "DKBParams",
    "RangeField",
    "Segment",
    "admissible_velocity",
    "bearing_angles",
    "boundary",
    "command_velocity",
    "eta",
    "project",
    "servo_reference",
]
