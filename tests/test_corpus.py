"""Corpus hands load and extract; the malformed one fails clearly; extraction is deterministic."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import CORPUS_HANDS, corpus_files, extraction, load_hand, tiered

from zee.catalog.files import read_catalog, write_catalog
from zee.errors import XmlSyntaxError
from zee.model.hand import HandModel


@pytest.mark.parametrize("name", tiered(CORPUS_HANDS))
def test_corpus_hand_extracts(name: str) -> None:
    result = extraction(name)
    assert result.catalog.actions, f"{name}: no action extracted"
    hand = load_hand(name)
    assert result.catalog.urdf_sha256 == hand.urdf_sha256


@pytest.mark.process
def test_malformed_heri_plugin_names_file_and_line(tmp_path: Path) -> None:
    urdf, srdf = corpus_files("heri_II_heriPlugin")
    with pytest.raises(XmlSyntaxError) as info:
        HandModel(urdf, srdf)
    assert info.value.file == str(urdf) and info.value.line is not None
    run = subprocess.run([sys.executable, "-m", "zee.cli", "extract", str(urdf), str(srdf), "-o", str(tmp_path / "o")],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert f"{urdf}:{info.value.line}: XML syntax error" in run.stderr
    assert not (tmp_path / "o").exists()


def test_model_facts_of_corpus_hands() -> None:
    svh = load_hand("schunk")
    assert svh.joint["left_hand_j4"].coupling.linear == (1.44889, 0.0)
    assert set(svh.joint_tips["left_hand_Finger_Spread"]) == {"index", "ring", "pinky"}
    heri = load_hand("heri_II")
    assert [f.name for f in heri.fingers] == ["finger_1", "finger_2", "finger_3", "thumb"]  # no virtual chains
    assert heri.finger["finger_1"].fingertip == "LFP1_3"  # LFP1_3_tip has no collision geometry
    assert heri.actuated == ["motor_finger1", "motor_finger2", "motor_finger3", "motor_thumb"]
    assert {j.name for j in heri.joints if j.kind == "passive"} == {"BASE__LFB1", "BASE__LFB2", "BASE__LFB3",
                                                                     "BASE__SFB1"}
    # Non-linear coupling evaluated and clamped to the follower's limits (0.56 upper for LFB1__LFP1_1).
    full = dict(zip([j.name for j in heri.joints], heri.full_positions(heri.closed_q), strict=True))
    assert full["LFB1__LFP1_1"] == 0.56
    x = 0.5
    assert heri.joint["SFB1__SFP1_1"].coupling.value(x) == pytest.approx(
        0.3378 * x**4 - 1.179 * x**3 + 1.103 * x**2 + 0.7363 * x + 0.01468
    )
    r3f = load_hand("robotiq_3f")  # chained mimics flattened; zero outside limits clamped into them
    assert r3f.actuated == ["palm_finger_1_joint", "finger_1_joint_1"]
    assert all(j.lower <= j.open <= j.upper for j in r3f.joints if j.kind != "mimic")
    two = load_hand("two_finger_mimic")
    assert two.joint["right_finger_to_right_fingertip"].coupling.leader == "base_to_left_finger"


def test_closed_bound_ties_go_to_lower_limit() -> None:
    spread = load_hand("test_ee_spread").joint["left_spread"]
    assert (spread.lower, spread.upper, spread.open, spread.closed) == (-0.3, 0.3, 0.0, -0.3)


def test_adjacent_links_are_not_collision_pairs() -> None:
    hand = load_hand("two_finger")
    objects = hand.geom.geometryObjects
    for a, b in hand.collision_pairs:
        ja, jb = objects[a].parentJoint, objects[b].parentJoint
        assert ja != jb and hand.model.parents[ja] != jb and hand.model.parents[jb] != ja


@pytest.mark.slow
def test_catalog_round_trip_is_exact(tmp_path: Path) -> None:
    catalog = extraction("schunk").catalog
    yaml_path, json_path = write_catalog(catalog, tmp_path)
    assert read_catalog(yaml_path) == catalog
    assert read_catalog(json_path) == catalog
    assert "kind: pinch_tight" in yaml_path.read_text()


@pytest.mark.process
def test_two_runs_write_byte_identical_files(tmp_path: Path) -> None:
    urdf, srdf = corpus_files("schunk")
    runs = {out: subprocess.Popen([sys.executable, "-m", "zee.cli", "extract", str(urdf), str(srdf), "-o", str(out),
                                   "-q"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            for out in (tmp_path / "a", tmp_path / "b")}  # side by side: two processes share nothing
    outputs = []
    for out, run in runs.items():
        _, err = run.communicate(timeout=240)
        assert run.returncode == 0, err.decode()
        outputs.append({p.name: p.read_bytes() for p in sorted(out.iterdir())})
    assert outputs[0] == outputs[1] and len(outputs[0]) == 2


@pytest.mark.process
def test_json_contract(tmp_path: Path) -> None:
    import json

    urdf, srdf = corpus_files("two_finger_mimic")
    run = subprocess.run([sys.executable, "-m", "zee.cli", "extract", str(urdf), str(srdf), "--json"],
                         capture_output=True, text=True, timeout=60, check=True)
    data = json.loads(run.stdout)
    kinds = {a["kind"]: a for a in data["actions"]}
    assert kinds["single_joint_multiple_tips"]["elements"] == ["base_to_left_finger"]
    assert kinds["single_joint_multiple_tips"]["fingers"] == ["finger_1", "finger_2"]
    assert kinds["pinch_loose"]["elements"] == ["finger_1", "finger_2"]
    assert kinds["pinch_loose"]["targets"] == {"base_to_left_finger": 0.5}
