"""Custom actions: composed, generic and timed — definitions, runtime definition, execution."""

from __future__ import annotations

import logging
import random
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import msgspec
import pytest
import zenoh
from conftest import catalog, corpus_files, load_hand, seeded_catalogs

from schemas import ActionCatalog, HandInfo
from schemas.catalog import Composed, Generic, InnerAction, TimedStep, Trig
from schemas.custom import (
    ComposedDefinition,
    Defined,
    DefinitionRequest,
    Described,
    DescribeRequest,
    GenericDefinition,
    TimedDefinition,
)
from schemas.messages import MSGPACK_ENCODER, ErrorReply, GoalResult, GoalStatus, GraspGoal
from services.extractor.service import ExtractorService
from zee import bus
from zee.bus import RpcError
from zee.catalog.actions import Resolver
from zee.catalog.definitions import DefinitionStore
from zee.catalog.files import write_catalog
from zee.catalog.source import HandSource
from zee.client import HandClient
from zee.extraction.custom import (
    EncodedCatalog,
    HandActions,
    definitions_path,
    read_definitions,
    write_definitions,
)
from zee.hands import bundled
from zee.stack import Stack

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.timeout(300)


@cache
def hand(name: str) -> tuple[HandInfo, ActionCatalog]:
    source = f"bundled:{name}" if name in bundled() else name
    return load_hand(source).info(name), catalog(source, name)


def trigs(catalog: ActionCatalog) -> list[InnerAction]:
    return [InnerAction("trig", a.elements) for a in catalog.actions if isinstance(a, Trig)]


# ------------------------------------------------------------------------------------------- resolution


def test_composed_of_every_trig_independent() -> None:
    info, catalog = hand("five_finger")
    (action,) = Resolver(info, catalog.actions).resolve([ComposedDefinition("fist", trigs(catalog), True)])
    assert isinstance(action, Composed)
    owners: dict[str, int] = {}
    for inner in trigs(catalog):
        trig = next(a for a in catalog.actions if a.name == "trig" and a.elements == inner.elements)
        for joint, value in trig.targets.items():
            owners[joint] = owners.get(joint, 0) + 1
            assert action.targets[joint] == value  # weight 1: the trig's own target
    assert set(owners) == set(action.targets) and max(owners.values()) == 1


def test_overlapping_independent_is_refused_naming_the_joint() -> None:
    info, catalog = hand("five_finger")
    overlapping = ComposedDefinition("clash", [InnerAction("trig", ["index"]), InnerAction("fing_flex", ["index"])],
                                     True)
    with pytest.raises(RpcError) as error:
        Resolver(info, catalog.actions).resolve([overlapping])
    assert error.value.code == "bad_request" and "index_mcp" in error.value.message


def test_weights_add_displacements_from_open() -> None:
    info, catalog = hand("five_finger")
    opened = {j.name: j.open for j in info.joints}
    definition = ComposedDefinition("mix", [InnerAction("trig", ["index"], 0.5), InnerAction("fing_flex", ["index"],
                                                                                             0.5)])
    (action,) = Resolver(info, catalog.actions).resolve([definition])
    trig = next(a for a in catalog.actions if a.name == "trig" and a.elements == ["index"])
    flex = next(a for a in catalog.actions if a.name == "fing_flex" and a.elements == ["index"])
    joint = next(iter(flex.targets))
    expected = opened[joint] + 0.5 * (trig.targets[joint] - opened[joint]) + 0.5 * (flex.targets[joint] - opened[joint])
    assert action.targets[joint] == pytest.approx(expected)
    release = ComposedDefinition("release", [InnerAction(i.action, i.elements, 0.0) for i in trigs(catalog)])
    (released,) = Resolver(info, catalog.actions).resolve([release])
    assert released.targets == {j: opened[j] for j in released.targets}


def test_bad_definitions_are_refused_with_reasons() -> None:
    info, catalog = hand("five_finger")
    resolver = Resolver(info, catalog.actions)
    cases = [
        ([ComposedDefinition("c", [InnerAction("wave")])], "unknown_action", "wave"),
        ([ComposedDefinition("a", [InnerAction("b")]), ComposedDefinition("b", [InnerAction("a")])], "bad_request",
         "cycle: a -> b -> a"),
        ([GenericDefinition("trig", {"index_mcp": 0.1})], "exists", "trig"),
        ([GenericDefinition("g", {"index_mcp": 0.1}), GenericDefinition("g", {"index_mcp": 0.2})], "exists", "g"),
        ([GenericDefinition("g", {"index_mcp": 99.0})], "out_of_range", "index_mcp"),
        ([GenericDefinition("g", {"tentacle": 0.0})], "unknown_element", "tentacle"),
        ([TimedDefinition("t", [TimedStep("trig", ["index"]), TimedStep("trig", ["nobody"])])], "unknown_element",
         "nobody"),
    ]
    for definitions, code, text in cases:
        with pytest.raises(RpcError) as error:
            resolver.resolve(definitions)
        assert error.value.code == code and text in error.value.message, (definitions, error.value)
    for payload, text in (
        (b'{"definition": {"kind": "timed", "name": "t", "steps": [{"action": "trig", "closure": 120}]}}', "<= 100"),
        (b'{"definition": {"kind": "timed", "name": "t", "steps": [{"action": "trig", "wait_before": -1}]}}', ">= 0"),
        (b"{}", "missing required field `definition`"),
        (b'{"definition": {"kind": "generic", "name": "g", "targets": {}}}', "length >= 1"),
    ):
        with pytest.raises(msgspec.ValidationError, match=text):
            msgspec.json.decode(payload, type=DefinitionRequest)


def test_definition_file_round_trips_exactly(tmp_path: Path) -> None:
    info, catalog = hand("five_finger")
    definitions = [
        GenericDefinition("point", {"index_mcp": 0.0, "middle_mcp": 1.2, "ring_mcp": 1.2}),
        ComposedDefinition("fist", trigs(catalog), True),
        TimedDefinition("wave", [TimedStep("trig", ["index"], 80.0, 0.0, 0.25), TimedStep("trig", ["index"], 0.0)]),
    ]
    path = definitions_path(tmp_path, "five_finger")
    write_definitions(path, definitions)
    original = path.read_bytes()
    actions = HandActions(info, catalog, path)
    assert actions.file_error is None and [a.name for a in actions.custom] == ["point", "fist", "wave"]
    write_definitions(path, actions.round_trip())  # file → catalog → file
    assert path.read_bytes() == original
    assert read_definitions(path) == definitions


def test_a_bad_file_changes_nothing(tmp_path: Path) -> None:
    info, catalog = hand("five_finger")
    path = definitions_path(tmp_path, "five_finger")
    path.write_text("actions:\n  - kind: generic\n    name: [unclosed\n")
    actions = HandActions(info, catalog, path)
    assert actions.file_error is not None and "YAML syntax error" in actions.file_error
    assert actions.catalog().actions == catalog.actions
    with pytest.raises(RpcError):
        actions.define(GenericDefinition("g", {"index_mcp": 0.1}))
    assert path.read_text() == "actions:\n  - kind: generic\n    name: [unclosed\n"
    good = definitions_path(tmp_path, "other")
    write_definitions(good, [GenericDefinition("g", {"index_mcp": 0.1})])
    before = good.read_bytes()
    actions = HandActions(info, catalog, good)
    with pytest.raises(RpcError):
        actions.define(ComposedDefinition("c", [InnerAction("wave")]))
    assert good.read_bytes() == before and [a.name for a in actions.custom] == ["g"]


# ------------------------------------------------------------------------------------------ persistence


def generic(name: str, index_mcp: float = 0.1) -> GenericDefinition:
    return GenericDefinition(name, {"index_mcp": index_mcp})


def test_a_define_appends_to_the_journal_and_the_next_start_folds_it_in(tmp_path: Path) -> None:
    info, catalog = hand("five_finger")
    path = definitions_path(tmp_path, "five_finger")
    write_definitions(path, [generic("a")])
    before = path.read_bytes()
    actions = HandActions(info, catalog, path)
    assert actions.store is not None
    for name in ("b", "c"):
        actions.define(generic(name))
    assert path.read_bytes() == before  # a define writes its own record, not the file
    assert len(actions.store.journal.read_bytes().splitlines()) == 3  # the header, then one line per define
    restarted = HandActions(info, catalog, path)
    assert restarted.custom == actions.custom and not actions.store.journal.exists()
    assert read_definitions(path) == [generic("a"), generic("b"), generic("c")]


def test_an_append_cut_short_at_any_byte_is_no_append(tmp_path: Path) -> None:
    """What a kill -9 in the middle of a define leaves: the set before it, never a broken file."""
    info, catalog = hand("five_finger")
    path = definitions_path(tmp_path, "five_finger")
    actions = HandActions(info, catalog, path)
    assert actions.store is not None
    actions.define(generic("a"))  # creates the journal (its header and this record in one write)
    one = actions.store.journal.read_bytes()
    actions.define(generic("b"))
    two = actions.store.journal.read_bytes()
    for cut in range(len(two) + 1):
        actions.store.journal.write_bytes(two[:cut])
        expected = [] if cut < len(one) else ["a"] if cut < len(two) else ["a", "b"]
        assert [d.name for d in DefinitionStore(path).load()] == expected, cut
    # The next define drops an append cut short rather than writing after it.
    actions.store.journal.write_bytes(two[:-3])
    store = DefinitionStore(path)
    assert [d.name for d in store.load()] == ["a"]
    store.append(generic("c"))
    assert [d.name for d in DefinitionStore(path).load()] == ["a", "c"]
    # A damaged line (a flipped byte) ends the journal there: what precedes it counts, nothing after it.
    damaged = bytearray(actions.store.journal.read_bytes())
    damaged[-5] ^= 0x01
    actions.store.journal.write_bytes(bytes(damaged))
    assert [d.name for d in DefinitionStore(path).load()] == ["a"]


def test_a_journal_of_another_version_of_the_file_is_ignored(tmp_path: Path,
                                                             caplog: pytest.LogCaptureFixture) -> None:
    """Replace and undefine rewrite the file: a journal left behind (a kill before its removal) or a file
    edited by hand since the journal was written do not bring back what was replaced or removed."""
    info, catalog = hand("five_finger")
    path = definitions_path(tmp_path, "five_finger")
    actions = HandActions(info, catalog, path)
    assert actions.store is not None
    for name in ("a", "b", "c"):
        actions.define(generic(name))
    journal = actions.store.journal.read_bytes()
    actions.undefine("b")
    actions.define(generic("a", 0.5), replace=True)
    assert not actions.store.journal.exists()
    actions.store.journal.write_bytes(journal)  # as if killed between the file's rename and the removal
    assert DefinitionStore(path).load() == [generic("a", 0.5), generic("c")]
    # Journaled actions only, all undefined: the file already holds the new set, so the journal must go.
    actions = HandActions(info, catalog, path)
    actions.define(generic("d"))
    actions.undefine("d")
    assert DefinitionStore(path).load() == [generic("a", 0.5), generic("c")]
    assert HandActions(info, catalog, path).definitions == [generic("a", 0.5), generic("c")]
    # The file edited by hand after a crash left a journal: the file wins, and the log names what was not loaded.
    actions.store.journal.write_bytes(journal)  # extends the file as it was before the edit
    write_definitions(path, [generic("e")])
    with caplog.at_level(logging.WARNING, logger="zee.extractor"):
        assert DefinitionStore(path).load() == [generic("e")]
    assert "(edited since?): not loaded: a, b, c" in caplog.text


@pytest.mark.process
def test_the_extractor_serves_the_kept_catalog_and_a_clean_stop_leaves_the_file_whole(tmp_path: Path) -> None:
    five = bundled()["five_finger"]
    seeded_catalogs(tmp_path, {"ff": "bundled:five_finger"})
    with bus.open_session(bus.peer_config([bus.loopback(bus.free_port())])) as session:
        service = ExtractorService(session, [HandSource.parse(f"ff={five[0]},{five[1]}")], tmp_path)
        try:
            for name in ("a", "b", "c"):
                service.define("ff", generic(name))
            service.undefine("ff", "b")
            got = bus.call(session, "zee/ff/catalog", None, ActionCatalog)  # a `get`, in msgpack
            assert got == service.catalogs["ff"] and [a.name for a in got.actions[-2:]] == ["a", "c"]
            json_got = bus.call(session, "zee/ff/catalog", None, ActionCatalog, fmt="json")
            assert json_got == got
            service.define("ff", generic("d"))
            assert DefinitionStore(definitions_path(tmp_path, "ff")).journal.exists()
        finally:
            service.close()
    assert read_definitions(definitions_path(tmp_path, "ff")) == [generic("a"), generic("c"), generic("d")]
    assert not DefinitionStore(definitions_path(tmp_path, "ff")).journal.exists()


# A process defining, replacing and undefining in a loop, saying what it is about to make the set and when
# that is done; the test kills it with SIGKILL at random moments.
DEFINER = """
import sys
from pathlib import Path
import msgspec
from schemas.custom import GenericDefinition
from zee.extraction.custom import HandActions
from zee.catalog.files import read_catalog
from zee.model.hand import HandModel
from zee.hands import bundled

info = HandModel(*bundled()["five_finger"]).info("five_finger")
actions = HandActions(info, read_catalog(Path(sys.argv[1])), Path(sys.argv[2]))
assert actions.file_error is None, actions.file_error
i = 1 + max((int(d.name[1:]) for d in actions.definitions), default=-1)  # names never used before
while True:
    names = [d.name for d in actions.definitions]
    if i % 7 == 3 and names:
        definitions = [d if d.name != names[0] else GenericDefinition(d.name, {"index_mcp": i / 1000})
                       for d in actions.definitions]
        op = lambda: actions.define(definitions[0], replace=True)
    elif i % 11 == 5 and names:
        definitions = actions.definitions[:-1]
        op = lambda: actions.undefine(names[-1])
    else:
        definitions = [*actions.definitions, GenericDefinition(f"d{i}", {"index_mcp": 0.1})]
        op = lambda: actions.define(definitions[-1])
    print("try", msgspec.json.encode(definitions).decode(), flush=True)
    op()
    print("done", msgspec.json.encode(actions.definitions).decode(), flush=True)
    i += 1
"""


@pytest.mark.process
def test_a_kill_at_any_moment_leaves_the_old_set_or_the_new(tmp_path: Path) -> None:
    info, catalog = hand("five_finger")
    catalog_path = write_catalog(catalog, tmp_path)[0]
    path = definitions_path(tmp_path, "five_finger")
    rng = random.Random(18)
    for _kill in range(8):
        child = subprocess.Popen([sys.executable, "-c", DEFINER, str(catalog_path), str(path)], cwd=ROOT,
                                 stdout=subprocess.PIPE, text=True)
        assert child.stdout is not None
        lines = [child.stdout.readline()]  # started (the start folds in what the last one journaled)
        time.sleep(rng.uniform(0.0, 0.3))
        child.send_signal(signal.SIGKILL)
        lines += child.stdout.readlines()
        assert child.wait() == -signal.SIGKILL  # killed, not failed
        done = next((line.split(" ", 1)[1] for line in reversed(lines) if line.startswith("done ")), None)
        tried = next((line.split(" ", 1)[1] for line in reversed(lines) if line.startswith("try ")), None)
        loaded = HandActions(info, catalog, path)
        assert loaded.file_error is None, loaded.file_error
        now = msgspec.json.encode(loaded.definitions).decode()
        assert now in {done and done.strip(), tried and tried.strip()} or (done is None and tried is None), lines[-2:]
    assert len(loaded.definitions) > 5  # the loop got somewhere


# A process whose file size limit (RLIMIT_FSIZE, as a full disk would) stops a define's append halfway.
FULL_DISK = """
import resource, signal, sys
from pathlib import Path
from schemas.custom import GenericDefinition
from zee.extraction.custom import HandActions
from zee.catalog.files import read_catalog
from zee.errors import RpcError
from zee.hands import bundled
from zee.model.hand import HandModel

info = HandModel(*bundled()["five_finger"]).info("five_finger")
actions = HandActions(info, read_catalog(Path(sys.argv[1])), Path(sys.argv[2]))
actions.define(GenericDefinition("a", {"index_mcp": 0.1}))
journal, catalog = actions.store.journal.read_bytes(), actions.catalog_msgpack()
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails (EFBIG) instead of the process
resource.setrlimit(resource.RLIMIT_FSIZE, (len(journal) + 10, resource.RLIM_INFINITY))
try:
    actions.define(GenericDefinition("b", {"index_mcp": 0.2}))
except RpcError as exc:
    print(exc.code, exc.message)
print(actions.store.journal.read_bytes() == journal, actions.catalog_msgpack() == catalog)
resource.setrlimit(resource.RLIMIT_FSIZE, (resource.RLIM_INFINITY, resource.RLIM_INFINITY))
actions.define(GenericDefinition("b", {"index_mcp": 0.2}))  # room again: the same define now works
"""


@pytest.mark.process
def test_a_define_that_cannot_be_written_says_so_and_changes_nothing(tmp_path: Path) -> None:
    _, catalog = hand("five_finger")
    path = definitions_path(tmp_path, "five_finger")
    done = subprocess.run([sys.executable, "-c", FULL_DISK, str(write_catalog(catalog, tmp_path)[0]), str(path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    refused, unchanged = done.stdout.splitlines()
    assert refused.startswith("internal hand five_finger: cannot write ") and refused.endswith(
        "File too large; nothing changed"), refused
    assert unchanged == "True True"  # the half-written record was taken back; the catalog is as it was
    assert DefinitionStore(path).load() == [generic("a"), generic("b", 0.2)]


def test_the_kept_catalog_encoding_is_the_catalog_encoded(tmp_path: Path) -> None:
    info, catalog = hand("five_finger")
    actions = HandActions(info, catalog, definitions_path(tmp_path, "five_finger"))
    assert actions.catalog_msgpack() == MSGPACK_ENCODER.encode(actions.catalog())
    for i in range(20):
        actions.define(generic(f"g{i}"))
    assert actions.catalog_msgpack() == MSGPACK_ENCODER.encode(actions.catalog())
    actions.define(generic("g3", 0.5), replace=True)
    actions.undefine("g5")
    assert actions.catalog_msgpack() == MSGPACK_ENCODER.encode(actions.catalog())
    assert msgspec.msgpack.decode(actions.catalog_msgpack(), type=ActionCatalog) == actions.catalog()


@pytest.mark.parametrize("count", [0, 15, 16, 65535, 65536])  # where msgpack's array header changes form
def test_a_kept_catalog_encoding_is_the_catalog_encoded_at_any_size(count: int) -> None:
    _, primitives = hand("five_finger")
    actions = [Generic(f"g{i}", [], {"j": i / 7}) for i in range(count)]
    catalog = msgspec.structs.replace(primitives, actions=actions[:count // 2])
    encoded = EncodedCatalog(catalog)
    encoded.extend(actions[count // 2:])
    assert bytes(encoded) == MSGPACK_ENCODER.encode(msgspec.structs.replace(catalog, actions=actions))


# -------------------------------------------------------------------------------------- on a running stack


def ask(session: zenoh.Session, key: str, payload: bytes) -> bytes | ErrorReply:
    """Raw bytes in; the reply's bytes, or the decoded error reply, out."""
    for reply in session.get(key, payload=payload, encoding="application/json", timeout=5):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        return bus.decode_payload(reply.err.payload.to_bytes(), ErrorReply, reply.err.encoding)
    raise AssertionError(f"no reply on {key}")


@pytest.mark.process
def test_runtime_definition_service_in_order(tmp_path: Path) -> None:
    """The reference framework's service tests, in order, on one running extractor."""
    five = bundled()["five_finger"]
    source = f"ff={five[0]},{five[1]}"
    with Stack(bus.free_port()) as stack:
        stack.extractor(source, catalogs=tmp_path)
        stack.wait_ready("ff", 60, services=("extractor",))
        session = stack.session
        define, describe = "zee/ff/rpc/define", "zee/ff/rpc/describe"
        time.sleep(0.3)

        def generic(name: str, targets: dict[str, float]) -> bytes:
            return msgspec.json.encode(DefinitionRequest(GenericDefinition(name, targets)))

        assert ask(session, define, b"").code == "bad_request"  # an empty request
        assert ask(session, define, generic("point", {})).code == "bad_request"  # a name with no targets
        defined = msgspec.json.decode(ask(session, define, generic("point", {"index_mcp": 0.4})), type=Defined)
        assert defined.action.targets == {"index_mcp": 0.4} and defined.persisted
        assert ask(session, define, generic("point", {"index_mcp": 0.2})).code == "exists"
        assert ask(session, define, generic("hook", {"index_joint_9": 0.2})).code == "unknown_element"
        ask(session, define, generic("hook", {"index_pip": 1.2, "middle_pip": 1.2}))
        assert [d.name for d in DefinitionStore(definitions_path(tmp_path, "ff")).load()] == ["point", "hook"]

        stack.stop("extractor")  # survives a restart
        stack.extractor(source, catalogs=tmp_path)
        stack.wait_ready("ff", 60, services=("extractor",))
        time.sleep(0.3)
        none = msgspec.json.decode(ask(session, describe, msgspec.json.encode(DescribeRequest("nope"))),
                                   type=Described)
        assert none.actions == []
        found = msgspec.json.decode(ask(session, describe, msgspec.json.encode(DescribeRequest("hook"))),
                                    type=Described)
        assert len(found.actions) == 1
        assert found.actions[0].targets == {"index_pip": 1.2, "middle_pip": 1.2}
        assert found.actions[0].elements == []


@pytest.fixture(scope="module")
def showcase(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """SVH and HERI II on dummy HALs; SVH's sequence from a definition file, HERI's defined at run time."""
    catalogs = seeded_catalogs(tmp_path_factory.mktemp("catalogs"), {"svh": "schunk", "heri": "heri_II"})
    svh_urdf, svh_srdf = corpus_files("schunk")
    heri_urdf, heri_srdf = corpus_files("heri_II")
    write_definitions(definitions_path(catalogs, "svh"), [
        ComposedDefinition("thumb_index_middle", [InnerAction("trig", ["thumb"]), InnerAction("tip_flex", ["index"]),
                                                  InnerAction("tip_flex", ["middle"])], True),
        TimedDefinition("timed_wide_grasp", [
            TimedStep("single_joint_multiple_tips_3", ["left_hand_Finger_Spread"], 100.0, 0.0, 0.3),
            TimedStep("single_joint_multiple_tips_3", ["left_hand_Thumb_Opposition"], 100.0, 0.2, 0.1),
            TimedStep("thumb_index_middle", [], 100.0, 0.4, 0.0),
        ]),
    ])
    with Stack(bus.free_port()) as stack:
        stack.extractor(f"svh={svh_urdf},{svh_srdf}", f"heri={heri_urdf},{heri_srdf}", catalogs=catalogs)
        stack.commander()
        stack.hal_dummy(f"svh={svh_urdf},{svh_srdf}", name="hal_svh")
        stack.hal_dummy(f"heri={heri_urdf},{heri_srdf}", name="hal_heri")
        stack.wait_ready("svh", 90)
        stack.wait_ready("heri", 90)
        yield stack


# A phase starts when its wait is over: early only by the time the commander took, within the tick that ended
# the previous phase, to stamp its end (as before, 50 ms); late only by what a loaded 2-core machine costs a
# process (a scheduler slice or a few), and for the first phase the goal's way from this process to the
# commander too. A wait skipped or doubled fails.
EARLY_S = 0.05
LATE_S = 0.15
FIRST_LATE_S = 0.25


def check_phases(result: GoalResult, steps: list[TimedStep], sent_ns: int) -> None:
    assert [p.action for p in result.phases] == [s.action for s in steps]
    first = (result.phases[0].started_ns - sent_ns) / 1e9
    assert steps[0].wait_before - EARLY_S <= first <= steps[0].wait_before + FIRST_LATE_S, first
    for previous, phase, step, prior in zip(result.phases, result.phases[1:], steps[1:], steps, strict=False):
        gap = (phase.started_ns - previous.finished_ns) / 1e9
        wait = prior.wait_after + step.wait_before
        assert wait - EARLY_S <= gap <= wait + LATE_S, (phase.action, gap, wait)
        assert previous.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)


@pytest.mark.process
def test_svh_timed_wide_grasp(showcase: Stack) -> None:
    with HandClient(showcase.session, "svh") as svh:
        timed = next(a for a in svh.actions().actions if a.name == "timed_wide_grasp")
        assert timed.kind == "timed"
        sent = time.time_ns()
        result = svh.grasp(GraspGoal("timed_wide_grasp", closure=100.0), timeout=60)
        assert result is not None and result.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT), result
        steps = [TimedStep("single_joint_multiple_tips_3", [], 100, 0.0, 0.3),
                 TimedStep("single_joint_multiple_tips_3", [], 100, 0.2, 0.1), TimedStep("thumb_index_middle", [],
                                                                                          100, 0.4, 0.0)]
        check_phases(result, steps, sent)
        for joint in ("left_hand_Thumb_Flexion", "left_hand_Index_Finger_Distal", "left_hand_Middle_Finger_Distal"):
            assert abs(result.error[joint]) < 0.02  # the last phase's pose was reached
        svh.grasp(GraspGoal("single_joint_multiple_tips_3", ["left_hand_Finger_Spread"], closure=0.0), timeout=20)


@pytest.mark.process
def test_heri_drill_defined_at_run_time(showcase: Stack) -> None:
    session = showcase.session
    hold = ComposedDefinition("hold_handle", [InnerAction("trig", ["finger_2"]), InnerAction("trig", ["finger_3"]),
                                              InnerAction("trig", ["thumb"])], True)
    steps = [TimedStep("hold_handle", [], 100.0, 0.0, 0.2), TimedStep("trig", ["finger_1"], 100.0, 0.3, 0.5),
             TimedStep("trig", ["finger_1"], 0.0, 0.0, 0.0)]
    for definition in (hold, TimedDefinition("drill", steps)):
        reply = bus.call(session, "zee/heri/rpc/define", DefinitionRequest(definition), Defined)
        assert reply.action.name == definition.name
    with HandClient(session, "heri") as heri:
        deadline = time.monotonic() + 5  # the commander picks the republished catalog up
        while "drill" not in {a.name for a in heri.actions().actions} and time.monotonic() < deadline:
            time.sleep(0.1)
        sent = time.time_ns()
        result = heri.grasp(GraspGoal("drill", closure=100.0), timeout=90)
        assert result is not None and result.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT), result
        check_phases(result, steps, sent)
        assert abs(result.positions["motor_finger1"]) < 0.02  # the trigger is released at the end
        for motor in ("motor_finger2", "motor_finger3", "motor_thumb"):  # the handle is still held
            assert result.positions[motor] > 0.3, motor
        # "release": every Trig at weight 0 returns the hand to open.
        trig_fingers = [a.elements for a in heri.actions().actions if a.kind == "trig"]
        release = ComposedDefinition("release", [InnerAction("trig", f, 0.0) for f in trig_fingers])
        bus.call(session, "zee/heri/rpc/define", DefinitionRequest(release), Defined)
        deadline = time.monotonic() + 5
        while "release" not in {a.name for a in heri.actions().actions} and time.monotonic() < deadline:
            time.sleep(0.1)
        opened = heri.grasp(GraspGoal("release", closure=100.0), timeout=30)
        assert opened is not None and opened.status == GoalStatus.SUCCEEDED, opened
        assert set(opened.positions) == {"motor_finger1", "motor_finger2", "motor_finger3", "motor_thumb"}
        assert all(abs(v) < 0.02 for v in opened.positions.values()), opened.positions
