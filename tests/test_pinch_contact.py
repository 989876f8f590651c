"""The first contact of a pinch is found to the stated resolution (pinch.CONTACT_RESOLUTION), no finer.

A search with the default resolution and one bisecting ~10,000 times finer must find the same pinches, and
every tip of the two contact poses must be within the resolution of each other: measured here with fresh
Pinocchio placements of the tip shapes, not with the search's own bound.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
import pytest
from conftest import load_hand
from test_clearance import extremes

from zee.extraction.pinch import CONTACT_RESOLUTION, PinchSearch
from zee.model.hand import HandModel

REFERENCE_RESOLUTION = 1e-9  # m: what 20+ bisections give on these hands, as the search did before


def tip_motion(hand: HandModel, fingers: tuple[str, ...], q0: np.ndarray, q1: np.ndarray) -> float:
    """How far (m) any tracked point of the fingers' tip shapes moves between the two actuated poses."""
    full0, full1 = hand.full_positions(q0), hand.full_positions(q1)
    return max(float(np.linalg.norm(extremes(hand, full1, g) - extremes(hand, full0, g), axis=1).max())
               for f in fingers for g in hand.finger[f].geometries)


def check_contacts(name: str) -> None:
    hand = load_hand(name)
    coarse, fine = PinchSearch(hand), PinchSearch(hand, resolution=REFERENCE_RESOLUTION)
    names = [f.name for f in hand.fingers if f.geometries and hand.tips_of([f.name])]
    found = 0
    for pair in combinations(names, 2):
        contact, reference = coarse.tight(pair), fine.tight(pair)
        assert (contact is None) == (reference is None), f"{name} {pair}: found by one search only"
        if contact is None or reference is None:
            continue
        found += 1
        moved = tip_motion(hand, pair, contact, reference)
        assert moved <= CONTACT_RESOLUTION + 1e-12, f"{name} {pair}: {1e3 * moved:.4f} mm from the reference"
        assert coarse.all_touch(contact, pair), f"{name} {pair}: the contact pose does not touch"
    assert found, f"{name}: no tight pinch to compare"


@pytest.mark.parametrize("name", ["bundled:three_finger", "bundled:parallel_gripper", "two_finger"])
def test_the_contact_is_within_the_resolution_of_a_finer_one(name: str) -> None:
    check_contacts(name)


@pytest.mark.slow
def test_svh_contacts_are_within_the_resolution_of_finer_ones() -> None:
    check_contacts("schunk")


@pytest.mark.parametrize("resolution", [0.0, -1e-5, float("nan")])
def test_a_resolution_that_is_not_positive_is_refused(resolution: float) -> None:
    with pytest.raises(ValueError, match="resolution"):
        PinchSearch(load_hand("two_finger"), resolution=resolution)
