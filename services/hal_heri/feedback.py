"""What the HERI HAL reads from the feedback about its own references: whether the server applies them
(the ``pos_ref`` column echoes the float64 sent, unchanged, spec §4.4) and whether a motor is stalled."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Final

import numpy as np
import numpy.typing as npt

from .config import HeriConfig

_REF_HISTORY: Final = 64  # sent references remembered to match against the pos_ref feedback
_REF_MATCH_TOL: Final = 1e-9  # the feedback is the float64 we sent, passed through unchanged


class SentReferences:
    """The last references sent on one link; :attr:`mismatch` counts the fresh states in a row whose
    ``pos_ref`` feedback matches none of them."""

    def __init__(self, motors: int) -> None:
        self._sent = np.full((_REF_HISTORY, motors), np.nan)  # ring buffer of sent motor references
        self._next = 0
        self._any = False  # something was sent since clear()
        self.mismatch = 0
        self.last: npt.NDArray[np.float64] | None = None  # the last reference sent, on any link

    def clear(self) -> None:
        """Forget the references of a previous link."""
        self._sent[:] = np.nan
        self._any = False
        self.mismatch = 0

    def add(self, position: npt.NDArray[np.float64]) -> None:
        self.last = position
        self._any = True
        self._sent[self._next] = position
        self._next = (self._next + 1) % _REF_HISTORY

    def check(self, fed_back: npt.NDArray[np.float64]) -> None:
        """Account for the ``pos_ref`` feedback of one fresh state."""
        if not self._any:
            self.mismatch = 0
            return
        hit = np.all(np.abs(self._sent - fed_back) <= _REF_MATCH_TOL, axis=1)
        self.mismatch = 0 if bool(hit.any()) else self.mismatch + 1


class StallDetector:
    """A motor is stalled when the reference is ahead by ``stall_error``, it pushes with at least
    ``stall_effort`` in that direction and moves slower than ``stall_velocity``, for ``stall_states`` states."""

    def __init__(self, names: Sequence[str], config: HeriConfig) -> None:
        self.names = tuple(names)
        self.config = config
        self._count = np.zeros(len(self.names), dtype=int)
        self.stalled: list[str] = []

    def reset(self) -> None:
        self._count[:] = 0

    def update(
        self,
        ref: npt.NDArray[np.float64] | None,
        q: npt.NDArray[np.float64],
        eff: npt.NDArray[np.float64],
        dq: npt.NDArray[np.float64],
    ) -> None:
        """Account for one fresh state; ``ref`` is the last reference sent (None: nothing sent yet)."""
        cfg = self.config
        if ref is None:
            self._count[:] = 0
            self.stalled = []
            return
        ahead = ref - q
        pushing = (
            (np.abs(ahead) > cfg.stall_error)
            & (eff * ahead > 0.0)
            & (np.abs(eff) >= cfg.stall_effort)
            & (np.abs(dq) <= cfg.stall_velocity)
        )
        self._count = np.where(pushing, self._count + 1, 0)
        self.stalled = [self.names[i] for i in np.flatnonzero(self._count >= cfg.stall_states)]
