"""Access control and authentication with the shipped example config, `deploy/router-acl.json5`.

The router (`zee.router --config deploy/router-acl.json5`, its own process) authenticates every
session with the users of the ACL's subjects, whose secrets `zee.credentials` generates for the run
(as compose.yaml's `secrets` service does); the services use the client files it writes.
The HAL runs in this process so its applied set-point count can be read exactly.
"""

from __future__ import annotations

import functools
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from statewatch import StateWatch

from schemas.custom import Defined, DefinitionRequest, Described, DescribeRequest
from schemas.messages import GoalStatus, GraspGoal, HandState, JointSetpoint
from services.hal_dummy.service import DummyHal
from zee import bus, credentials, fleet
from zee.client import HandClient
from zee.hal import HalRunner, Reference
from zee.hands import bundled
from zee.model import HandModel
from zee.router import RouterProcess, client_env

pytestmark = [pytest.mark.process, pytest.mark.timeout(90)]

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ACL = DEPLOY / "router-acl.json5"
HAND = "left"  # the config's HAL identities are hal-left and hal-right
FILES = bundled()["five_finger"]
SOURCE = f"{HAND}={FILES[0]},{FILES[1]}"


@functools.cache
def secrets_dir() -> Path:
    out = Path(tempfile.mkdtemp(prefix="zee-acl-secrets-"))
    credentials.write_deployment(out, credentials.acl_users(ACL), env={})
    return out


def client_file(user: str) -> Path:
    return secrets_dir() / "clients" / f"{user}.json5"


def session_config(user: str, endpoint: str, password: str | None = None) -> zenoh.Config:
    conf = bus.session_config(env={bus.ENV_CONFIG: str(client_file(user)), bus.ENV_CONNECT: endpoint})
    # A test must fail fast, not wait for a router forever like a service does.
    conf.insert_json5("connect/timeout_ms", "5000")
    if password is not None:
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return conf


class Deployment:
    def __init__(self, log_dir: Path) -> None:
        self.log_dir = log_dir
        self.router = RouterProcess(
            bus.free_port(), config=ACL, log_acl=True, log_path=log_dir / "router.log",
            # The file names the dictionary at its container path; point at the one generated here.
            cfg=[("transport/auth/usrpwd/dictionary_file", json.dumps(str(secrets_dir() / "credentials.txt")))],
        )
        self.services: list[subprocess.Popen[bytes]] = []

    def service(self, user: str, module: str, *args: str) -> None:
        out = open(self.log_dir / f"{user}.log", "ab")  # noqa: SIM115 - the child owns it
        env = client_env([self.router.endpoint], **{bus.ENV_CONFIG: str(client_file(user))})
        self.services.append(subprocess.Popen([sys.executable, "-m", module, *args], env=env, stdout=out,
                                              stderr=out))
        out.close()

    def router_log(self) -> str:
        return (self.log_dir / "router.log").read_text(errors="replace")

    def denied(self, user: str, action: str, key: str) -> bool:
        """Whether the router logged that ``user`` may not ``action`` (e.g. "Put (ingress)") on ``key``.

        zenoh 1.10 logs decisions at trace level (`zee router --log-acl`) as `<zid> on
        ...+Username(<user>)+... is unauthorized to <action> on <key>`, where a cached decision
        names declarations "Declare/Undeclare Queryable" and a per-message one "Declare Queryable".
        """
        text = re.sub(r"\x1b\[[0-9;]*m", "", self.router_log())
        return any(f"Username({user})" in line and "is unauthorized to " in line and f"{action} on {key}" in line
                   for line in text.splitlines())

    def stop(self) -> None:
        for p in self.services:
            p.terminate()
        for p in self.services:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        self.router.__exit__()


class WitnessHal(DummyHal):
    """The dummy hand, remembering the goal of every reference it was asked to move to."""

    def __init__(self) -> None:
        super().__init__(HAND, HandModel(*FILES))
        self.goals: set[str | None] = set()

    def move(self, ref: Reference) -> None:
        self.goals.add(ref.goal_id)
        super().move(ref)


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    d = Deployment(tmp_path_factory.mktemp("acl"))
    d.router.start()
    try:
        d.service("extractor", "services.extractor.service", SOURCE)
        d.service("commander", "services.commander.service")
        d.service("recorder", "zee.recorder", "record", "--output", str(d.log_dir / "mcap"))
        yield d
    finally:
        d.stop()


@pytest.fixture(scope="module")
def hal(deployment: Deployment) -> Iterator[HalRunner]:
    with HalRunner(WitnessHal(), config=session_config("hal-left", deployment.router.endpoint)) as runner:
        yield runner


@pytest.fixture(scope="module")
def operator(deployment: Deployment, hal: HalRunner) -> Iterator[zenoh.Session]:
    with bus.open_session(session_config("operator", deployment.router.endpoint)) as s:
        deadline = time.monotonic() + 40
        while {"hal", "commander", "extractor"} - fleet.alive_services(s, timeout=1.0).get(HAND, set()):
            assert time.monotonic() < deadline, f"not ready: {fleet.alive_services(s)}"
            time.sleep(0.2)
        yield s


def flood(session: zenoh.Session, key: str, messages: list[object], seconds: float) -> int:
    publisher = bus.MsgPublisher(session, key)
    sent = 0
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline:
            publisher.put(messages[sent % len(messages)])
            sent += 1
            time.sleep(0.005)
    finally:
        publisher.close()
    return sent


def test_setpoints_from_a_non_commander_never_reach_the_hal(deployment: Deployment, hal: HalRunner,
                                                            operator: zenoh.Session) -> None:
    states = StateWatch(operator, HAND)
    try:
        before = np.array(states.fresh(5).position)  # the operator session receives states
        # Fully valid set-points (every joint to its upper limit, a goal id of their own): only the
        # policy can stop them. The commander streams holding set-points meanwhile, so the HAL's
        # applied count grows anyway; the goal ids that reached move() tell whose were applied.
        core = hal.core
        rogue = [JointSetpoint(hand=HAND, seq=i, stamp_ns=time.time_ns(), names=list(core.names),
                               position=core.upper.tolist(), goal_id=f"rogue{i}") for i in range(100)]
        sent = flood(operator, bus.KeySpace().hand(HAND).setpoint, rogue, 0.6)
        states.fresh(5, states=20)  # the HAL has looped on well past the flood
        assert sent > 50
        witness = hal.hal
        assert isinstance(witness, WitnessHal)
        assert not {g for g in witness.goals if g and g.startswith("rogue")}
        assert hal.stats().setpoint_garbage == 0 and hal.stats().setpoints_rejected == 0
        assert np.allclose(states.fresh(5).position, before, atol=1e-6), "the hand moved"
        # (the rogue session was alive the whole time: it kept receiving states)
    finally:
        states.close()
    assert deployment.denied("operator", "Put (ingress)", f"zee/{HAND}/setpoint"), deployment.router_log()[-3000:]


def test_commander_setpoints_do_arrive(hal: HalRunner, operator: zenoh.Session) -> None:
    applied = hal.stats().setpoints_applied
    with HandClient(operator, HAND) as client:
        goal = client.send(GraspGoal("trig", ["index"], closure=80.0))
        result = client.wait(goal, 20)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, result
        assert result.positions["index_mcp"] > 0.1
        assert hal.stats().setpoints_applied > applied
        witness = hal.hal
        assert isinstance(witness, WitnessHal) and goal in witness.goals
        client.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=20)


def test_a_hal_may_publish_only_its_own_state(deployment: Deployment, hal: HalRunner,
                                              operator: zenoh.Session) -> None:
    # hal-left's credentials, but the state key of another hand: the router drops it.
    with bus.open_session(session_config("hal-left", deployment.router.endpoint)) as impostor:
        states = StateWatch(operator, "right")
        try:
            time.sleep(0.3)
            fake = HandState(hand="right", seq=0, stamp_ns=time.time_ns(), names=["j"], position=[0.0])
            assert flood(impostor, bus.KeySpace().hand("right").state, [fake], 0.3) > 20
            time.sleep(0.2)
            assert states.count == 0
        finally:
            states.close()
    assert deployment.denied("hal-left", "Put (ingress)", "zee/right/state")


def test_an_operator_cannot_serve_the_grasp_rpc(deployment: Deployment, hal: HalRunner,
                                                operator: zenoh.Session) -> None:
    # A fake queryable on the commander's key, in another session (a session's own queries also
    # reach its local queryables, router or not), would hijack goals if the router routed to it.
    hijacked = threading.Event()
    with bus.open_session(session_config("operator", deployment.router.endpoint)) as rogue:
        fake = rogue.declare_queryable(bus.KeySpace().hand(HAND).rpc("grasp"), lambda _q: hijacked.set())
        try:
            time.sleep(0.3)
            with HandClient(operator, HAND) as client:
                for closure in (30.0, 60.0, 0.0):  # every goal moves the finger
                    result = client.grasp(GraspGoal("trig", ["middle"], closure=closure), timeout=20)
                    assert result is not None and result.status == GoalStatus.SUCCEEDED
            assert not hijacked.is_set()
        finally:
            fake.undeclare()
    assert deployment.denied("operator", "Queryable (ingress)", f"zee/{HAND}/rpc/grasp")


def test_ls_and_the_compose_health_checks_work_under_the_policy(deployment: Deployment, hal: HalRunner,
                                                                operator: zenoh.Session) -> None:
    rows = fleet.list_hands(operator, window_s=0.5)
    assert [(r.hand, r.hal_kind, r.commander) for r in rows] == [(HAND, "dummy", True)]
    assert rows[0].catalog_actions and rows[0].state_rate_hz and rows[0].state_rate_hz > 400
    # What compose.yaml runs as health checks, each with its service's own credentials.
    checks = {"hal-left": ["--service", "hal", "--hand", HAND], "commander": ["--service", "commander", "--hand", HAND],
              "extractor": ["--service", "extractor", "--hand", HAND], "recorder": ["--query", "zee/@recorder/status"]}
    for user, args in checks.items():
        env = client_env([deployment.router.endpoint], **{bus.ENV_CONFIG: str(client_file(user))})
        done = subprocess.run([sys.executable, "-m", "zee.fleet", "health", *args], env=env, capture_output=True,
                              timeout=30)
        assert done.returncode == 0, (user, done.stderr)


def test_a_wrong_password_is_refused(deployment: Deployment) -> None:
    with pytest.raises(zenoh.ZError):
        zenoh.open(session_config("commander", deployment.router.endpoint, password="guess")).close()


def test_define_and_describe_work_under_the_policy(deployment: Deployment, hal: HalRunner,
                                                   operator: zenoh.Session) -> None:
    keys = bus.KeySpace().hand(HAND)
    request = msgspec.json.decode(json.dumps({"definition": {
        "kind": "generic", "name": "acl_point",
        "targets": {"index_mcp": 0.0, "middle_mcp": 1.2, "ring_mcp": 1.2, "little_mcp": 1.2}}}), type=DefinitionRequest)
    defined = bus.call(operator, keys.rpc("define"), request, Defined, timeout=10)
    assert defined.action.name == "acl_point"
    described = bus.call(operator, keys.rpc("describe"), DescribeRequest("acl_point"), Described, timeout=10)
    assert [a.name for a in described.actions] == ["acl_point"]
    # The commander took the new catalog from the extractor: the action runs.
    with HandClient(operator, HAND) as client:
        deadline = time.monotonic() + 10
        while "acl_point" not in {a.name for a in client.actions().actions}:
            assert time.monotonic() < deadline, "the commander never got the new catalog"
            time.sleep(0.2)
        result = client.grasp(GraspGoal("acl_point", closure=50.0), timeout=20)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, result
        client.grasp(GraspGoal("acl_point", closure=0.0), timeout=20)


def test_goal_requests_reach_the_recorder(deployment: Deployment, hal: HalRunner, operator: zenoh.Session) -> None:
    # What the recorder subscribes to, with the recorder's own credentials: the commander's puts of
    # each accepted goal's request must get through the router.
    requests: list[str] = []
    with bus.open_session(session_config("recorder", deployment.router.endpoint)) as recorder:
        sub = recorder.declare_subscriber(bus.KeySpace().hand(HAND).goals, lambda s: requests.append(str(s.key_expr)))
        try:
            time.sleep(0.5)
            with HandClient(operator, HAND) as client:
                goal = client.send(GraspGoal("trig", ["ring"], closure=30.0))
                assert client.wait(goal, 20) is not None
                client.grasp(GraspGoal("trig", ["ring"], closure=0.0), timeout=20)
            time.sleep(0.3)
        finally:
            sub.undeclare()
    assert f"zee/{HAND}/goal/{goal}/request" in requests, sorted(set(requests))[:20]
    assert f"zee/{HAND}/goal/{goal}/result" in requests


JUNK = ["zee/junk/x", f"zee/{HAND}/junk", f"zee/{HAND}/goal/g1/junk", f"zee/{HAND}/alive/junk", "zee/@recorder/junk",
        f"zee/{HAND}/model/junk", "elsewhere/x"]


def test_puts_outside_the_key_space_are_denied_to_every_role(deployment: Deployment, hal: HalRunner,
                                                              operator: zenoh.Session) -> None:
    seen: list[str] = []
    with bus.open_session(session_config("recorder", deployment.router.endpoint)) as watcher:
        subs = [watcher.declare_subscriber(k, lambda s: seen.append(str(s.key_expr)))
                for k in ("zee/**", "zee/@recorder/**")]
        try:
            time.sleep(0.3)
            for user in ("operator", "commander", "extractor", "recorder", "hal-left"):
                with bus.open_session(session_config(user, deployment.router.endpoint)) as s:
                    time.sleep(0.3)
                    for key in JUNK:
                        for _ in range(5):
                            s.put(key, b"\x00" * 64)
                    time.sleep(0.3)
        finally:
            for sub in subs:
                sub.undeclare()
    junk = [k for k in seen if k in JUNK]
    assert not junk, sorted(set(junk))
    for user in ("operator", "commander", "extractor", "hal-left"):
        assert deployment.denied(user, "Put (ingress)", "zee/junk/x"), user
