"""``zee replay`` onto a bus where a stack runs (#13): safe by default. Every service and the replay are OS processes.

The log is recorded from a stack serving five_finger as hand ``rs``; the live stack serves a different hand,
parallel_gripper, under the same id, so anything of the log that reached the live keys would show (other joint
names, another catalog, foreign goal ids, older sequence numbers).
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from conftest import dummy_stack

from schemas.messages import GoalStatus, GraspGoal, HandState
from zee import bus
from zee.client import HandClient
from zee.log.goals import recorded_goals
from zee.log.info import log_info
from zee.log.reader import decode, iter_log
from zee.log.replay import REPLAY_PREFIX

pytestmark = [pytest.mark.process, pytest.mark.timeout(240)]

ROOT = Path(__file__).resolve().parents[1]
HAND = "rs"
SPACE = bus.KeySpace()


def record_demo(log: Path, tmp: Path) -> list[str]:
    """A short session of five_finger as ``rs`` (two goals), recorded; returns the recorded goal ids."""
    with dummy_stack({HAND: "bundled:five_finger"}, log_dir=tmp / "rec-services") as stack:
        stack.recorder(log)
        assert stack.session is not None
        with HandClient(stack.session, HAND) as client:
            for goal in (GraspGoal("trig", ["index"], closure=60.0), GraspGoal("trig", ["middle"], closure=60.0)):
                result = client.grasp(goal, timeout=20)
                assert result is not None
        time.sleep(0.5)
    goals = recorded_goals([log], HAND)
    assert len(goals) == 2 and all(g.request for g in goals)
    return [g.goal_id for g in goals]


class Watch:
    """Everything the live bus carries on the hand's keys, and what arrives under ``replay/``."""

    def __init__(self, session: zenoh.Session) -> None:
        keys = SPACE.hand(HAND)
        self.lock = threading.Lock()
        self.state_names: set[tuple[str, ...]] = set()
        self.state_seqs: list[int] = []
        self.catalogs = 0
        self.models = 0
        self.goal_keys: set[str] = set()
        self.replayed = 0
        decoder = msgspec.msgpack.Decoder(HandState)

        def on_state(sample: zenoh.Sample) -> None:
            st = decoder.decode(sample.payload.to_bytes())
            with self.lock:
                self.state_names.add(tuple(st.names))
                self.state_seqs.append(st.seq)

        def count(what: str) -> zenoh.handlers.Callback:
            def cb(_sample: zenoh.Sample) -> None:
                with self.lock:
                    setattr(self, what, getattr(self, what) + 1)

            return cb

        def on_goal(sample: zenoh.Sample) -> None:
            with self.lock:
                self.goal_keys.add(str(sample.key_expr))

        self.subs = [
            session.declare_subscriber(keys.state, on_state),
            session.declare_subscriber(keys.catalog, count("catalogs")),
            session.declare_subscriber(keys.model, count("models")),
            session.declare_subscriber(f"{keys.base}/goal/**", on_goal),
            session.declare_subscriber(f"{REPLAY_PREFIX}/**", count("replayed")),
        ]

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()


def replay_cli(log: Path, port: int, *extra: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "zee.logtools", "replay", str(log), "--port", str(port),
                           "--speed", "2", "--wait", "1.5", *extra], cwd=ROOT, capture_output=True, text=True,
                          timeout=120, env={**os.environ, bus.ENV_AUTH: "1"})  # --connect to the stack's own mesh


def test_replay_of_a_demo_log_leaves_a_running_stack_alone(tmp_path: Path) -> None:
    """Default: the log goes out under replay/ and the live hand's catalog, model, state and goals see none of it;
    the live recording holds only the live hand's states, with no sequence restarts. --live is refused while
    the hand's HAL is alive, naming it, and sends nothing."""
    log = tmp_path / "demo.mcap"
    recorded_ids = record_demo(log, tmp_path)
    live_log = tmp_path / "live.mcap"
    with dummy_stack({HAND: "bundled:parallel_gripper"}, log_dir=tmp_path / "live-services") as stack:
        port = stack.port
        stack.recorder(live_log)
        assert stack.session is not None
        with HandClient(stack.session, HAND) as client:
            before = client.actions()
            time.sleep(0.5)  # the latched catalog and model have reached the watcher's cache-less subscribers
            watch = Watch(stack.session)
            time.sleep(0.3)
            done = replay_cli(log, port)
            assert done.returncode == 0, done.stderr
            assert "publishing under 'replay/'" in done.stderr
            published = msgspec.json.decode(done.stdout.splitlines()[-1])["published"]
            refused = replay_cli(log, port, "--live")
            time.sleep(0.3)
            watch.close()
            after = client.actions()
            live_goal = client.grasp(GraspGoal("pinch_tight", ["left_jaw", "right_jaw"], closure=50.0), timeout=20)
        time.sleep(0.3)
    assert published > 100 and watch.replayed == published  # it did replay: under replay/, all of it
    assert refused.returncode == 2, refused.stderr
    assert "refused" in refused.stderr and SPACE.hand(HAND).alive("hal") in refused.stderr, refused.stderr
    # Nothing of the log on the live keys, from either run.
    assert after == before and watch.catalogs == 0 and watch.models == 0
    recorded_names = {tuple(decode(m).names)
                      for m in iter_log([log], topics={SPACE.hand(HAND).state})}
    [names] = watch.state_names  # the gripper's joints only, never the recorded five_finger's
    assert names not in recorded_names and len(watch.state_seqs) > 200
    assert watch.state_seqs == sorted(watch.state_seqs)
    assert not any(g in key for key in watch.goal_keys for g in recorded_ids), watch.goal_keys
    assert live_goal is not None and live_goal.status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)
    info = log_info([live_log])
    state = info.channels[SPACE.hand(HAND).state]
    assert state.restarts == 0 and not any(t.startswith(REPLAY_PREFIX) for t in info.channels)
    live_names = {tuple(decode(m).names) for m in iter_log([live_log], topics={state.topic})}
    assert live_names == {names}
