"""`zee demo` on the wild hands, files as they are (issue #12): every goal succeeds, the hand id is the robot
name, and the arm of the Panda is never streamed nor moved."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pytest
from wildhands import ROOT, wild_extraction, wild_files, wild_model

from zee import bus
from zee.catalog.files import write_catalog
from zee.log.goals import recorded_setpoints
from zee.log.reader import decode, iter_log

pytestmark = pytest.mark.process

HANDS = {"panda": "panda", "shadow": "shadowhand_motor", "robotiq_2f85": "robotiq_gripper",
         "allegro": "allegro_hand_right"}


def demo(name: str, tmp_path: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    urdf, srdf = wild_files(name)
    catalogs = tmp_path / "catalogs"
    # The test session's extraction, which the demo's extractor reads instead of extracting again (it still
    # loads the description and checks the catalog was extracted from exactly these files).
    write_catalog(wild_extraction(name).catalog, catalogs)
    argv = [sys.executable, "-m", "zee.cli", "demo", str(urdf), *([str(srdf)] if srdf else []),
            "--port", str(bus.free_port()), "--catalogs", str(catalogs), *extra]
    return subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600)


# The Robotiq one also takes a xacro argument, which the demo passes on to every service it starts.
DEMOS = {"allegro": [], "shadow": [], "robotiq_2f85": ["--xacro-arg", "com_port:=/dev/null"]}  # the longest first
PANDA_TEST = "test_demo_never_streams_nor_moves_the_panda_arm"


def selected(request: pytest.FixtureRequest) -> list[str]:
    """The demos the selected tests of this module check, the longest first."""
    items = [item for item in request.session.items if item.module is request.module]
    names = [name for name in DEMOS if any(getattr(item, "callspec", None) is not None
                                           and item.callspec.params.get("name") == name for item in items)]
    return names + ["panda"] * any(item.name == PANDA_TEST for item in items)


@pytest.fixture(scope="module")
def demos(request: pytest.FixtureRequest,
          tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, tuple[Future, Path]]]:
    """The demos the selected tests check, two at a time from the first of them on (each demo is its own stack
    on its own port, its goals paced by the hand's velocity limits, not by the CPU): each test waits for its
    own (name -> its run, its directory). The Allegro's alone takes ~50 s (no velocity limits in its URDF:
    1 rad/s for every joint); the others run meanwhile."""
    wanted = selected(request)
    for name in wanted:
        wild_extraction(name)  # here, not in two threads at once (a session's cache, shared by other tests)
    with ThreadPoolExecutor(2) as pool:
        runs = {}
        for name in wanted:
            directory = tmp_path_factory.mktemp(name)
            extra = ["--record", str(directory / "panda.mcap")] if name == "panda" else ["--no-record", *DEMOS[name]]
            runs[name] = (pool.submit(demo, name, directory, *extra), directory)
        yield runs


@pytest.mark.parametrize("name", sorted(DEMOS))
def test_demo_runs_every_goal(name: str, demos: dict[str, tuple[Future, Path]]) -> None:
    run = demos[name][0].result()
    assert run.returncode == 0, run.stdout + run.stderr[-4000:]
    assert f"zee demo on {HANDS[name]}" in run.stdout
    assert "succeeded" in run.stdout


def test_demo_never_streams_nor_moves_the_panda_arm(demos: dict[str, tuple[Future, Path]]) -> None:
    future, directory = demos["panda"]
    log = directory / "panda.mcap"
    run = future.result()
    assert run.returncode == 0, run.stdout + run.stderr[-4000:]
    arm = set(wild_model("panda").outside)
    setpoints = recorded_setpoints([log], "panda")
    assert setpoints and all(not arm & set(s.names) for _, s in setpoints)
    held = {name: wild_model("panda").joint[name].open for name in arm}
    states = [decode(m) for m in iter_log([log], topics={bus.KeySpace().hand("panda").state})]
    assert states and all(arm <= set(state.names) for state in states)  # reported, held at the open value
    for state in states:
        for name, position in zip(state.names, state.position, strict=True):
            if name in arm:
                assert position == pytest.approx(held[name], abs=1e-12)


def test_the_demo_pinch_by_aperture_stays_within_what_the_tips_open_to() -> None:
    """LEAP's index-middle pinch opens to 10.4 mm: the demo's 20 mm goal was refused and `zee demo` exited 1."""
    from schemas.catalog import ActionListing, ActionSummary
    from zee.cli.embedded import demo_goals

    listing = ActionListing("h", [ActionSummary("pinch_tight", "pinch_tight", ["a", "b"], {"j": 1.0}),
                                  ActionSummary("pinch_tight", "pinch_tight", ["a", "c"], {"j": 1.0})])
    apertures = [g.aperture for g in demo_goals(listing, {("a", "b"): 0.0104, ("a", "c"): 0.08})]
    assert apertures == [None, 0.0052, None]  # one pinch of each kind: a-b by aperture, a-c not
    assert [g.aperture for g in demo_goals(listing)] == [None, 0.02, None]
