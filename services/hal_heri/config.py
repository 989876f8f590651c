"""How the HERI HAL talks to XBot2: endpoints, what it sends in every row, and its supervision times."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from .xbot2.command import ControlMode
from .xbot2.endpoints import Endpoints
from .xbot2.heri_ii import HERI_MOTOR_STIFFNESS
from .xbot2.state import STALE_STATE_AGE_S


@dataclass(frozen=True)
class HeriConfig:
    """How :class:`HeriHal` talks to XBot2. Times in seconds; defaults suit the 5 ms ``nrt_main``."""

    endpoints: Endpoints = field(default_factory=Endpoints.ipc)  # §2.2: ipc is the server default
    stiffness: float = HERI_MOTOR_STIFFNESS  # Nm/rad, sent in every row
    damping: float = 0.0  # Nm·s/rad; 0 is what the emulator (and a resting hand) reports
    ctrl_mode: int = int(ControlMode.POS_IMPEDANCE)  # position + stiffness + damping (§5.3)
    stale_cycles: int = 25  # HAL cycles without a new state before xbot2_stale (50 ms at 500 Hz)
    stale_age_s: float = STALE_STATE_AGE_S  # estimated state age above which it is stale (as pyxbot, §7.4)
    lost_after_s: float = 0.5  # no valid state this long → xbot2_lost and reconnect; < the 1 s timeout
    health_period_s: float = 1.0
    service_timeout_s: float = 1.0  # per service call (pyxbot: 5 s; shorter so reconnects are quick)
    reconnect_period_s: float = 0.25  # pause between failed connection attempts
    startup_wait_s: float = 3.0  # open() waits this long for the first state (bounded: never hangs)
    event_hold_s: float = 0.5
    not_applied_states: int = 20  # fresh states in a row whose pos_ref matches nothing we sent
    extra_source: Literal["model", "xbot2"] = "model"  # where mimic-follower positions come from
    # A motor is stalled when the reference is ahead by stall_error, it pushes with at least
    # stall_effort in that direction and moves slower than stall_velocity, for stall_states states.
    stall_error: float = 0.02
    stall_effort: float = 0.2
    stall_velocity: float = 0.05
    stall_states: int = 5

    def __post_init__(self) -> None:
        for name in ("stiffness", "damping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if not 0 <= self.ctrl_mode <= int(ControlMode.ALL):
            raise ValueError(f"ctrl_mode must be a bit mask in [0, 63], got {self.ctrl_mode}")
        if self.stale_cycles < 1 or self.not_applied_states < 1 or self.stall_states < 1:
            raise ValueError("stale_cycles, not_applied_states and stall_states must be >= 1")
        for name in ("stale_age_s", "lost_after_s", "health_period_s", "service_timeout_s", "reconnect_period_s"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"{name} must be > 0")
        if self.extra_source not in ("model", "xbot2"):
            raise ValueError("extra_source must be 'model' or 'xbot2'")
