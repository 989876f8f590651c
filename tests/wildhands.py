"""The "wild" corpus: real hand descriptions as their users check them out (from $ZEE_HANDS_WILD or
../shared/hands-wild), used exactly as they are. Loads and extractions are cached per test session."""

from __future__ import annotations

import os
from functools import cache
from pathlib import Path

import pytest

from zee.extraction.extract import Extraction, extract
from zee.model.hand import HandModel

ROOT = Path(__file__).resolve().parents[1]
WILD = Path(os.environ.get("ZEE_HANDS_WILD", ROOT.parent / "shared" / "hands-wild"))

# name -> (URDF, SRDF or None), as the "Must show" gives them
FILES: dict[str, tuple[str, str | None]] = {
    "panda": ("panda/panda_description/urdf/panda.urdf", "panda/panda_moveit_config/config/panda.srdf"),
    "panda_no_srdf": ("panda/panda_description/urdf/panda.urdf", None),
    "shadow": ("shadow/sr_description/robots/sr_hand.urdf.xacro",
               "shadow/sr_moveit_hand_config/config/shadowhands_prefix.srdf.xacro"),
    "robotiq_2f85": ("robotiq_2f85/robotiq_description/urdf/robotiq_2f_85_gripper.urdf.xacro", None),
    "allegro": ("allegro/allegro_hand_description/allegro_hand_description_right.urdf", None),
}


def wild_path(relative: str) -> Path:
    if not WILD.is_dir():
        pytest.skip(f"wild hand corpus not found at {WILD} (set ZEE_HANDS_WILD)")
    return WILD / relative


def wild_files(name: str) -> tuple[Path, Path | None]:
    urdf, srdf = FILES[name]
    return wild_path(urdf), wild_path(srdf) if srdf else None


@cache
def wild_model(name: str) -> HandModel:
    return HandModel(*wild_files(name))


@cache
def wild_extraction(name: str) -> Extraction:
    return extract(wild_model(name))
