"""Where a hand comes from: its URDF (+ SRDF) files, or a bundled hand's name, and its id on the key space.

`HandSource` is the `HAND=URDF[,SRDF]` argument every service takes; `resolve_hand` is the `URDF [SRDF]`
pair of the commands (`zee extract`, `zee up`, `zee render`, ...). Both fall back to the bundled hands.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from zee.errors import ZeeError
from zee.hands import DEFAULT_HAND, bundled
from zee.keys import validate_hand_id
from zee.model.handinput import HandOptions

if TYPE_CHECKING:
    from zee.model.hand import HandModel


@dataclass(frozen=True)
class HandSource:
    hand: str | None  # None: the URDF's robot name
    urdf: Path
    srdf: Path | None  # None: the fingers are inferred from the URDF

    @classmethod
    def parse(cls, text: str) -> HandSource:
        """`HAND=URDF[,SRDF]`, `URDF[,SRDF]` (the hand id is the robot name), or the name of a bundled hand."""
        hand, sep, files = text.rpartition("=") if "=" in text else ("", "", text)
        urdf, _, srdf = files.partition(",")
        if not sep and "," not in text and not Path(urdf).suffix:
            hands = bundled()
            if text not in hands:
                raise ZeeError(f"'{text}' is not a bundled hand ({', '.join(hands)}); use HAND=URDF[,SRDF]")
            return cls(text, *hands[text])
        if not urdf:
            raise ZeeError(f"'{text}': use HAND=URDF[,SRDF]")
        return cls(validate_hand_id(hand) if sep else None, Path(urdf), Path(srdf) if srdf else None)

    def load(self, options: HandOptions | None = None) -> tuple[str, HandModel]:
        """(hand id, model): the id is the given one, else the URDF's robot name."""
        model = (options or HandOptions()).load(self.urdf, self.srdf)
        return self.hand or validate_hand_id(model.name), model


def resolve_hand(urdf: str | None, srdf: str | None) -> tuple[Path, Path | None]:
    """URDF (+ SRDF) paths from the arguments: files, a bundled hand's name, or nothing (the default hand).
    Without an SRDF the fingers are inferred from the URDF."""
    hands = bundled()
    if urdf is None or (srdf is None and urdf in hands):
        name = urdf or DEFAULT_HAND
        return hands[name]
    if srdf is None and not Path(urdf).suffix:
        known = ", ".join(hands)
        raise ZeeError(f"'{urdf}' is neither a URDF file nor one of the bundled hands: {known}")
    return Path(urdf), Path(srdf) if srdf is not None else None
