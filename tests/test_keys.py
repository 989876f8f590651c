"""The key space (DESIGN §7) as code: :mod:`zee.keys` builds every key, and no other module spells one."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from schemas.catalog import ActionCatalog
from schemas.export import JSON_DIR, TOP_LEVEL
from schemas.hand import HandInfo
from schemas.messages import GoalFeedback, GoalResult, GraspGoal, HandState, JointSetpoint
from schemas.recorder import RECORDER_TYPES
from zee import bus, keys
from zee.keys import HandKeys, InvalidKeyChunk, KeySpace, message_type

ROOT = Path(__file__).resolve().parents[1]


def test_the_recorder_and_hal_keys_sit_beside_the_hands() -> None:
    space = KeySpace(prefix="site")
    h = space.hand("h1")
    assert space.recorder("status") == "site/zee/@recorder/status"
    assert [space.recorder(w) for w in ("start", "stop")] == ["site/zee/@recorder/start", "site/zee/@recorder/stop"]
    assert space.liveliness_topic == "site/zee/@liveliness"
    assert space.all == "site/zee/**"
    assert space.any_alive == "site/zee/**/alive/**"
    assert space.all_alive() == "site/zee/*/alive/*" and space.all_alive("hal") == "site/zee/*/alive/hal"
    assert h.hal_info == "site/zee/h1/hal/info"
    assert h.alive_any == "site/zee/h1/alive/*"
    assert h.goal_request("g") == "site/zee/h1/goal/g/request"
    assert h.goal_requests == "site/zee/h1/goal/*/request"
    assert h.sim("snapshot") == "site/zee/h1/sim/snapshot"
    assert space.all_rpc("grasp") == "site/zee/*/rpc/grasp" and space.all_goal_results == "site/zee/*/goal/*/result"


def test_a_space_is_found_again_from_its_base() -> None:
    for space in (KeySpace(), KeySpace(prefix="a/b"), KeySpace(root="bench")):
        assert KeySpace.from_base(space.base) == space


def test_liveliness_keys_split_into_hand_and_service() -> None:
    space = KeySpace()
    assert space.alive_service("zee/h1/alive/hal") == ("h1", "hal")
    assert space.alive_service("zee/h1/alive/hal/extra") == ("h1", None)
    assert space.alive_service("other/h1/alive/hal") == (None, None)


@pytest.mark.parametrize("bad", ["", "a/b", "*", "x y"])
def test_bad_names_raise_a_typed_error(bad: str) -> None:
    with pytest.raises(InvalidKeyChunk):
        KeySpace().hand("h").sim(bad)
    with pytest.raises(InvalidKeyChunk):
        KeySpace().hand("h").alive(bad)


def test_unknown_queries_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown recorder query"):
        KeySpace().recorder("reboot")
    with pytest.raises(ValueError, match="unknown rpc"):
        KeySpace().all_rpc("reboot")


def test_every_published_key_names_its_message_type() -> None:
    for space in (KeySpace(), KeySpace(prefix="lab")):
        h = space.hand("h1")
        assert {
            h.state: message_type(h.state, space),
            h.setpoint: message_type(h.setpoint, space),
            h.model: message_type(h.model, space),
            h.catalog: message_type(h.catalog, space),
            h.goal_request("g"): message_type(h.goal_request("g"), space),
            h.goal_feedback("g"): message_type(h.goal_feedback("g"), space),
            h.goal_result("g"): message_type(h.goal_result("g"), space),
        } == {
            h.state: HandState, h.setpoint: JointSetpoint, h.model: HandInfo, h.catalog: ActionCatalog,
            h.goal_request("g"): GraspGoal, h.goal_feedback("g"): GoalFeedback, h.goal_result("g"): GoalResult,
        }
        assert set(keys.PUBLISHED_TYPES) == {HandState, JointSetpoint, HandInfo, ActionCatalog, GraspGoal,
                                             GoalFeedback, GoalResult}
        for untyped in (h.rpc("grasp"), h.alive("hal"), h.hal_info, f"{h.base}/goal/g/other", f"{h.base}/x",
                        space.liveliness_topic, space.recorder("status")):
            assert message_type(untyped, space) is None, untyped
    assert message_type("lab/zee/h1/state") is None  # outside the default space


def test_bus_reexports_the_one_key_space() -> None:
    assert bus.KeySpace is KeySpace and bus.HandKeys is HandKeys and bus.validate_chunk is keys.validate_chunk
    assert bus.InvalidHandId is keys.InvalidHandId and bus.RPC_NAMES is keys.RPC_NAMES


@pytest.mark.process
def test_the_key_space_imports_without_zenoh() -> None:
    code = "import sys, zee.keys; print('zenoh' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr


# A chunk of DESIGN §7 next to a formatted value in an f-string: a key spelled out.
_KEY_CHUNK = re.compile(r"(^|/)(alive|rpc|goal|sim|model|catalog|state|setpoint|@recorder|@liveliness|hal/info)(/|$)")
# Places that spell such text and are not keys, with the reason.
_NOT_KEYS = {
    ("services/commander/service.py", "f'{slot.hand}/state'"),  # a log message naming what came from an intruder
    ("zee/log/info.py", "f\"{match['base']}/goal/*\""),  # the row label of `zee log info` (goals of one hand)
    ("bench/fleet.py", "f'{space.base}/{group_of(hands[0])}-$*/setpoint'"),  # one group of hands: a `$*` chunk
}


def spelled_keys(paths: list[Path], root: Path = ROOT) -> list[tuple[str, str]]:
    found = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.JoinedStr):
                continue
            texts = [v.value for v in node.values if isinstance(v, ast.Constant)]
            if any(isinstance(v, ast.FormattedValue) for v in node.values) and any(_KEY_CHUNK.search(t) for t in texts):
                found.append((path.relative_to(root).as_posix(), ast.unparse(node)))
    return found


def test_the_scan_finds_a_spelled_key(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text('"""Not a key: zee/<hand>/state."""\nKEY = f"{base}/alive/{service}"\nOK = f"{base}/{suffix}"\n')
    assert spelled_keys([probe], tmp_path) == [("probe.py", "f'{base}/alive/{service}'")]


# Files left out, with the reason.
_NOT_SCANNED = {
    "zee/keys.py": "the one place keys are built",
}


def test_no_module_spells_a_key_of_its_own() -> None:
    sources = [p for d in ("zee", "services", "bench") for p in sorted((ROOT / d).rglob("*.py"))
               if p.relative_to(ROOT).as_posix() not in _NOT_SCANNED]
    assert [k for k in spelled_keys(sources) if k not in _NOT_KEYS] == []


def test_every_message_on_a_key_has_an_exported_json_schema() -> None:
    exported = {p.name for p in JSON_DIR.glob("*.schema.json")}
    for t in (*keys.PUBLISHED_TYPES, *RECORDER_TYPES):
        assert t in TOP_LEVEL and f"{t.__name__}.schema.json" in exported, t.__name__
