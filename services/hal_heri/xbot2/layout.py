"""The binary conventions state and command messages share (spec §3): little-endian, packed,
row-major, and the integer ranges of their header fields. Values are checked here as they are turned
into the arrays the messages hold, so a bad one raises :class:`InvalidFieldError` before any byte is
written.
"""

from __future__ import annotations

from typing import Any, Final

import numpy as np
import numpy.typing as npt

from .errors import InvalidFieldError

U32_MAX: Final = 2**32 - 1
U64_MAX: Final = 2**64 - 1
I32_MIN: Final = -(2**31)
I32_MAX: Final = 2**31 - 1
# Sequence counters (state and command) are uint32 and wrap: ``(seq + 1) & SEQ_MASK``.
SEQ_MASK: Final = U32_MAX

Buffer = bytes | bytearray | memoryview


def as_bytes(buf: Buffer) -> bytes:
    """Decoded arrays are read-only views; owning immutable bytes keeps them from changing later."""
    return buf if isinstance(buf, bytes) else bytes(buf)


def float_matrix(value: npt.ArrayLike, cols: int, what: str) -> npt.NDArray[np.float64]:
    """``value`` as an (n, cols) float64 matrix; an empty input is (0, cols)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(f"{what}: not convertible to float64 ({exc})") from None
    if arr.size == 0 and arr.ndim <= 1:
        arr = arr.reshape(0, cols)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise InvalidFieldError(f"{what}: expected shape (n, {cols}), got {arr.shape}")
    return arr


def int_vector(value: npt.ArrayLike, what: str, lo: int, hi: int) -> npt.NDArray[np.int64]:
    """``value`` as a 1-D int64 vector whose entries lie in ``[lo, hi]``."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InvalidFieldError(f"{what}: not an integer array ({exc})") from None
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    if arr.ndim == 2 and arr.shape[1] == 1:  # pyxbot passes ctrl_mode as (K, 1)
        arr = arr[:, 0]
    if arr.ndim != 1 or not (np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_):
        raise InvalidFieldError(f"{what}: expected a 1-D integer array, got {arr.dtype}{arr.shape}")
    arr = arr.astype(np.int64)
    if arr.min() < lo or arr.max() > hi:
        raise InvalidFieldError(f"{what}: values must lie in [{lo}, {hi}]")
    return arr


def readonly(arr: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """``arr`` made read-only in place (a decoded message must not change under its reader)."""
    arr.flags.writeable = False
    return arr
