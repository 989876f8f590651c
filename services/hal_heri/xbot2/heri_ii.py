"""The HERI II hand as its XBot2 configuration sets it up (spec §12.5, §12.6): what the emulator
emulates and what the HAL commands by default."""

from __future__ import annotations

from typing import Final

# hand_info motors_stiffness (§12.5), Nm/rad: what a HERI motor reports as its gain at rest. Commanding
# the same value means switching to mode 25 does not change how stiff the hand is.
HERI_MOTOR_STIFFNESS: Final = 1.9815
# /jm/tx_filter_cutoff (§12.6), Hz: the joint-safety reference filter's cutoff.
HERI_FILTER_CUTOFF_HZ: Final = 2.0
# /jm/enable_safety: false (§12.6): XBot2 joint safety is off, so a HAL clamps to the limits itself.
HERI_SAFETY_ENABLED: Final = False
