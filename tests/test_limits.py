"""Bounds on what zee reads: oversized descriptions, meshes, expressions and definitions fail fast and typed."""

from __future__ import annotations

import json
import os
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from conftest import catalog, eventually, seeded_catalogs
from handtext import SRDF, URDF, write_hand

from schemas.catalog import InnerAction
from schemas.custom import ComposedDefinition, Defined, DefinitionRequest, Described, GenericDefinition
from zee import bus
from zee.bus import RpcError
from zee.errors import BadExpression, DegenerateMesh, LimitExceeded
from zee.extraction.custom import (
    HandActions,
    definition_yaml,
    definitions_path,
    definitions_text,
    write_definitions,
)
from zee.hands import bundled
from zee.model.expr import ExpressionError, compile_expression
from zee.model.hand import HandModel
from zee.stack import Stack

ROOT = Path(__file__).resolve().parents[1]

# Loads a hand in a fresh process and prints what happened, how long the load took and the peak memory.
PROBE = """
import json, sys, time
from zee.errors import ZeeError
from zee.model.hand import HandModel
start = time.perf_counter()
try:
    HandModel(sys.argv[1], sys.argv[2])
    outcome = "loaded"
except ZeeError as exc:
    outcome = f"{exc.code}: {exc}"
# VmHWM, not ru_maxrss: the latter keeps the forking parent's peak across exec (pytest's, hundreds of MB).
hwm_kb = next(int(line.split()[1]) for line in open("/proc/self/status") if line.startswith("VmHWM:"))
print(json.dumps({"outcome": outcome, "seconds": time.perf_counter() - start, "peak_mb": hwm_kb / 1024}))
"""


def probe(urdf: Path, srdf: Path, **env: str) -> dict[str, object]:
    done = subprocess.run([sys.executable, "-c", PROBE, str(urdf), str(srdf)], capture_output=True, text=True,
                          timeout=120, cwd=ROOT, env={**os.environ, **env})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def many_fingers_hand(directory: Path, fingers: int, joints_per_finger: int = 4) -> tuple[Path, Path]:
    links = ['<link name="palm"><collision><geometry><box size="0.1 0.1 0.02"/></geometry></collision></link>']
    joints, groups = [], []
    for f in range(fingers):
        parent = "palm"
        for k in range(joints_per_finger):
            link = f"f{f}_{k}"
            links.append(f'<link name="{link}"><collision><origin xyz="0 0 0.01"/>'
                         '<geometry><box size="0.01 0.01 0.02"/></geometry></collision></link>')
            origin = f"{0.02 * f} 0 0" if k == 0 else "0 0 0.02"
            joints.append(f'<joint name="f{f}_j{k}" type="revolute"><parent link="{parent}"/><child link="{link}"/>'
                          f'<origin xyz="{origin}"/><axis xyz="1 0 0"/>'
                          '<limit lower="0" upper="1.5" velocity="1" effort="1"/></joint>')
            parent = link
        groups.append(f'<group name="finger{f}"><chain base_link="palm" tip_link="{parent}"/></group>')
    return write_hand(directory, f'<robot name="big">{"".join(links + joints)}</robot>',
                      f'<robot name="big">{"".join(groups)}</robot>')


@pytest.mark.process
def test_a_thousand_joint_description_is_refused_fast_and_small(tmp_path: Path) -> None:
    urdf, srdf = many_fingers_hand(tmp_path, 250)  # 1000 moving joints, 1001 links
    result = probe(urdf, srdf)
    assert str(result["outcome"]).startswith("limit_exceeded:")
    assert "ZEE_MAX_LINKS" in str(result["outcome"])
    assert float(result["seconds"]) < 2.0
    assert float(result["peak_mb"]) < 500


@pytest.mark.process
def test_a_limit_names_how_to_raise_it_and_raising_it_works(tmp_path: Path) -> None:
    urdf, srdf = many_fingers_hand(tmp_path, 3)  # 12 moving joints
    refused = probe(urdf, srdf, ZEE_MAX_MOVING_JOINTS="8")
    assert refused["outcome"] == (
        f"limit_exceeded: {urdf}: 12 moving joints is above the limit of 8 (raise it with ZEE_MAX_MOVING_JOINTS=N)"
    )
    assert probe(urdf, srdf, ZEE_MAX_MOVING_JOINTS="12")["outcome"] == "loaded"
    assert str(probe(urdf, srdf, ZEE_MAX_MOVING_JOINTS="many")["outcome"]).startswith("limit_exceeded:")


def hand_with_mesh(directory: Path, mesh: Path) -> tuple[Path, Path]:
    left_box = '<geometry><box size="0.005 0.01 0.04"/></geometry></collision></link>\n  <link name="right">'
    urdf = URDF.replace(left_box, left_box.replace('<box size="0.005 0.01 0.04"/>', f'<mesh filename="{mesh.name}"/>'))
    assert mesh.name in urdf
    return write_hand(directory, urdf, SRDF)


@pytest.mark.process
def test_a_huge_mesh_is_refused_before_it_is_read(tmp_path: Path) -> None:
    mesh = tmp_path / "huge.stl"
    with mesh.open("wb") as f:  # 100 MB, sparse: nothing is written but its size
        f.truncate(100 << 20)
    result = probe(*hand_with_mesh(tmp_path, mesh))
    assert str(result["outcome"]).startswith("limit_exceeded:")
    assert "mesh bytes" in str(result["outcome"]) and "link 'left'" in str(result["outcome"])
    assert float(result["seconds"]) < 2.0
    assert float(result["peak_mb"]) < 500


def test_a_binary_stl_over_the_triangle_limit_is_refused_from_its_header(tmp_path: Path) -> None:
    mesh = tmp_path / "dense.stl"
    mesh.write_bytes(b"\0" * 80 + struct.pack("<I", 5_000_000))
    with pytest.raises(LimitExceeded, match="5000000 mesh triangles is above the limit of 1000000"):
        HandModel(*hand_with_mesh(tmp_path, mesh))


def flat_stl(path: Path, triangles: int) -> None:
    with path.open("wb") as f:
        f.write(b"\0" * 80 + struct.pack("<I", triangles))
        for i in range(triangles):
            x, y = 0.001 * (i % 7), 0.001 * (i % 11)
            f.write(struct.pack("<12fH", 0, 0, 1, x, y, 0, x + 0.01, y, 0, x, y + 0.01, 0, 0))


@pytest.mark.process
def test_a_flat_mesh_is_a_typed_error_not_a_crash(tmp_path: Path) -> None:
    flat_stl(tmp_path / "flat.stl", 2000)
    urdf, srdf = hand_with_mesh(tmp_path, tmp_path / "flat.stl")
    with pytest.raises(DegenerateMesh, match=r"link 'left'.*has no volume"):
        HandModel(urdf, srdf)
    # Through the CLI, as a user meets it: qhull used to kill the extraction with a segmentation fault.
    done = subprocess.run([sys.executable, "-m", "zee.cli", "extract", str(urdf), str(srdf)], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 2, done.stderr
    assert "has no volume" in done.stderr


def test_deep_and_long_expressions_are_typed_errors() -> None:
    with pytest.raises(ExpressionError, match="1000 expression depth is above the limit of 64"):
        compile_expression("+".join(["x"] * 999) + "*1")  # 1000 terms: recursion used to blow up
    with pytest.raises(ExpressionError, match=r"nested too deeply|too many nested parentheses"):
        compile_expression("(" * 500 + "x" + ")" * 500)
    with pytest.raises(ExpressionError, match="expression chars is above the limit of 2000"):
        compile_expression("x+" * 1500 + "x")
    assert compile_expression("0.3*x^2 - sin(x)/2")(1.0) == pytest.approx(0.3 - 0.42073549240394825)


def test_a_deep_coupling_names_its_file_line_and_joint(tmp_path: Path) -> None:
    deep = "+".join(["x"] * 300)
    urdf = URDF.replace('<mimic joint="left_joint" multiplier="-1" offset="0"/>',
                        f'<mimic joint="left_joint" nlFunPos="{deep}"/>')
    with pytest.raises(BadExpression) as caught:
        HandModel(*write_hand(tmp_path, urdf))
    mimic_line = next(i for i, line in enumerate(urdf.splitlines(), 1) if "nlFunPos" in line)
    assert caught.value.line == mimic_line and caught.value.element == "joint 'right_joint'"
    assert "ZEE_MAX_EXPRESSION_DEPTH" in str(caught.value)


def test_oversized_description_files_are_refused_unread(tmp_path: Path) -> None:
    urdf, srdf = write_hand(tmp_path)
    with urdf.open("a") as f:
        f.truncate(17 << 20)
    with pytest.raises(LimitExceeded, match="file bytes is above the limit"):
        HandModel(urdf, srdf)


# ------------------------------------------------------------------------------------------- definitions


@pytest.fixture(scope="module")
def five_finger() -> tuple[object, object]:
    model = HandModel(*bundled()["five_finger"])
    return model.info("five_finger"), catalog("bundled:five_finger")


def chained(i: int) -> ComposedDefinition:
    """Definition i refers to definition i-1: a chain as deep as there are definitions."""
    previous = InnerAction(f"c{i - 1}") if i else InnerAction("trig", ["thumb"])
    return ComposedDefinition(f"c{i}", [InnerAction("trig", ["index"]), previous])


def test_a_definition_with_too_many_inner_actions_is_refused_at_decode() -> None:
    inner = [{"action": "trig", "elements": ["index"]}] * 100_000
    payload = msgspec.json.encode({"definition": {"kind": "composed", "name": "huge", "inner": inner}})
    with pytest.raises(msgspec.ValidationError, match=r"length <= 64 - at `\$.definition.inner`"):
        msgspec.json.decode(payload, type=DefinitionRequest)


@pytest.mark.slow
def test_defining_costs_the_same_with_three_thousand_definitions(five_finger, tmp_path: Path) -> None:
    info, catalog = five_finger
    actions = HandActions(info, catalog, tmp_path / "five_finger.actions.yaml")
    for i in range(2800):
        actions.define(chained(i))
    few = HandActions(info, catalog, tmp_path / "few" / "five_finger.actions.yaml")

    def cost(hand: HandActions, i: int) -> float:
        start = time.thread_time()  # CPU time of this thread: other processes' load does not count
        hand.define(chained(i))  # validated and persisted
        hand.catalog_msgpack()  # and the catalog encoded, as the extractor publishes it
        return time.thread_time() - start

    # The last 200 of 3000 against the first 200 of another hand, alternately: both under the same load.
    first, last = [], []
    for i in range(200):
        first.append(cost(few, i))
        last.append(cost(actions, 2800 + i))
    # It was linear: every define re-checked all the others, then rewrote the whole file and re-encoded the
    # whole catalog.
    assert statistics.median(last) <= 2 * statistics.median(first), (statistics.median(first),
                                                                       statistics.median(last))
    # A file of a 3000-deep chain loads (the resolver no longer recurses per reference) into the same actions.
    path = tmp_path / "whole" / "five_finger.actions.yaml"
    write_definitions(path, actions.definitions)
    assert HandActions(info, catalog, path).custom == actions.custom
    # So does the journal of those 3000 defines.
    assert HandActions(info, catalog, tmp_path / "five_finger.actions.yaml").custom == actions.custom


@pytest.mark.process
def test_over_zenoh_a_define_with_3000_definitions_costs_no_more_than_twice_one_with_none(tmp_path: Path) -> None:
    """End to end: a query to a real extractor process (validation, persistence, the catalog published to a
    subscriber, the reply). One hand holds 2800 definitions, another none; defines alternate between them, so
    both are timed under the same load."""
    five = bundled()["five_finger"]
    write_definitions(definitions_path(seeded_catalogs(tmp_path, {"full": "bundled:five_finger",
                                                                  "empty": "bundled:five_finger"}), "full"),
                      [chained(i) for i in range(2800)])
    with Stack(bus.free_port()) as stack:
        assert stack.session is not None
        stack.extractor(f"full={five[0]},{five[1]}", f"empty={five[0]},{five[1]}", catalogs=tmp_path)
        stack.wait_ready("full", 60, services=("extractor",))
        stack.wait_ready("empty", 60, services=("extractor",))
        catalogs: dict[str, bytes] = {}

        def on_catalog(sample: zenoh.Sample) -> None:
            catalogs[str(sample.key_expr).split("/")[1]] = sample.payload.to_bytes()

        listener = bus.declare_latched_subscriber(stack.session, "zee/*/catalog", on_catalog)
        seconds: dict[str, list[float]] = {"full": [], "empty": []}
        for i in range(200):
            for hand, index in (("full", 2800 + i), ("empty", i)):
                start = time.perf_counter()
                bus.call(stack.session, f"zee/{hand}/rpc/define", DefinitionRequest(chained(index)), Defined,
                         timeout=10)
                seconds[hand].append(time.perf_counter() - start)
        full, empty = statistics.median(seconds["full"]), statistics.median(seconds["empty"])
        assert full <= 2 * empty, (full, empty)  # 3x on main: the whole file rewritten, the whole catalog encoded
        primitives = len(catalog("bundled:five_finger").actions)
        assert eventually(lambda: len(msgspec.msgpack.decode(catalogs.get("full", b"\x80"), type=dict).get(
            "actions", [])) == primitives + 3000)
        listener.undeclare()


def test_the_definition_file_written_from_fragments_is_the_file_written_whole(five_finger, tmp_path: Path) -> None:
    definitions = [chained(0), chained(1), GenericDefinition("point", {"index_mcp": 0.0, "middle_mcp": 1.2})]
    path = tmp_path / "whole.yaml"
    write_definitions(path, definitions)
    assert definitions_text([definition_yaml(d) for d in definitions]) == path.read_text()
    write_definitions(path, [])
    assert definitions_text([]) == path.read_text()
    info, catalog = five_finger
    persisted = HandActions(info, catalog, tmp_path / "five_finger.actions.yaml")
    for definition in definitions:
        persisted.define(definition)  # journaled
    write_definitions(path, definitions)
    restarted = HandActions(info, catalog, tmp_path / "five_finger.actions.yaml")  # folds the journal in
    assert restarted.definitions == definitions and not restarted.store.journal.exists()
    assert (tmp_path / "five_finger.actions.yaml").read_text() == path.read_text()


def test_the_definition_count_is_bounded(five_finger, monkeypatch: pytest.MonkeyPatch) -> None:
    info, catalog = five_finger
    monkeypatch.setenv("ZEE_MAX_DEFINITIONS", "3")
    actions = HandActions(info, catalog)
    for i in range(3):
        actions.define(chained(i))
    with pytest.raises(RpcError) as caught:
        actions.define(chained(3))
    assert caught.value.code == "limit_exceeded" and "ZEE_MAX_DEFINITIONS" in caught.value.message
    assert len(actions.custom) == 3  # nothing changed


def test_incremental_definitions_keep_the_whole_file_rules(five_finger) -> None:
    info, catalog = five_finger
    actions = HandActions(info, catalog)
    actions.define(chained(0))
    with pytest.raises(RpcError, match="already exists"):
        actions.define(chained(0))
    with pytest.raises(RpcError, match="already exists"):
        actions.define(GenericDefinition("trig", {"index_mcp": 0.1}))
    with pytest.raises(RpcError, match="cycle: loop -> loop"):
        actions.define(ComposedDefinition("loop", [InnerAction("loop")]))
    with pytest.raises(RpcError, match="has no action 'c5'"):
        actions.define(chained(6))
    assert [a.name for a in actions.custom] == ["c0"]


@pytest.mark.process
def test_an_error_reply_quotes_a_huge_input_only_in_part(pair) -> None:
    server, client = pair
    name = "x" * (1 << 20)

    def refuse(_request: msgspec.Struct, _query: object) -> None:
        raise RpcError("unknown_action", f"hand tiny has no action '{name}'")  # as if the request had named it

    queryable = bus.declare_rpc(server, "zee/tiny/rpc/describe", msgspec.Struct, refuse)
    try:
        assert eventually(lambda: bool(list(client.get("zee/tiny/rpc/describe", timeout=1.0))))
        with pytest.raises(RpcError) as caught:
            bus.call(client, "zee/tiny/rpc/describe", None, Described, timeout=2.0)
        assert caught.value.code == "unknown_action"
        assert caught.value.message.startswith("hand tiny has no action 'xxx")
        assert len(caught.value.message) <= bus.MAX_ERROR_MESSAGE + 10
    finally:
        queryable.undeclare()
