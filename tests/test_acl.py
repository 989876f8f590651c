"""Access control and authentication with the shipped example config, `deploy/router-acl.json5`.

The router (`zee.router --config deploy/router-acl.json5`, its own process) authenticates every
session with the users of the ACL's subjects, whose secrets `zee.credentials` generates for the run
(as compose.yaml's `secrets` service does); the services use the client files it writes.
The HAL runs in this process so its applied set-point count can be read exactly.

The same roles (zee/access.py) inside `zee up`'s embedded mesh: its seed is a router, every service presents
its role's user, and a raw zenoh process holding one role's password can do that role's operations only.
"""

from __future__ import annotations

import functools
import json
import os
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
from zee import access, bus, credentials, fleet
from zee.client import HandClient
from zee.hal import HalRunner, Reference
from zee.hands import bundled
from zee.model.hand import HandModel
from zee.router import RouterProcess, client_env
from zee.stack import Stack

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
    # States reach the operator (a loaded 2-core machine runs a 500 Hz HAL at 150-400 Hz: no rate window here).
    assert rows[0].catalog_actions and rows[0].state_rate_hz and rows[0].state_age_s is not None
    assert rows[0].state_age_s < 1.0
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


# ------------------------------------------------------------------------------ the embedded mesh's roles

def test_the_shipped_config_holds_the_roles_of_zee_access() -> None:
    # One definition of the roles: what the hardened router enforces is what `zee up` enforces.
    def normalised(block: dict[str, object]) -> object:
        return json.loads(zenoh.Config.from_json5(json.dumps({"access_control": block})).get_json("access_control"))

    shipped = json.loads(zenoh.Config.from_file(str(ACL)).get_json("access_control"))
    assert shipped == normalised(access.access_control([HAND, "right"]))


GHOST = "ghost"  # a hand the stack was told about (it has a hal-ghost user) but that nothing serves
NOBODY = "nobody"  # a hand the stack was not told about
# What each probe does (kind, key); the raw process does all of them, tagging each with its user.
PROBES = {
    "put state": ("put", f"zee/{GHOST}/state"),
    "put another hand's state": ("put", f"zee/{NOBODY}/state"),
    "put set-point": ("put", f"zee/{GHOST}/setpoint"),
    "put catalog": ("put", f"zee/{GHOST}/catalog"),
    "put goal result": ("put", f"zee/{GHOST}/goal/g1/result"),
    "put junk": ("put", "zee/junk/x"),
    "serve grasp": ("serve", f"zee/{GHOST}/rpc/grasp"),
    "serve define": ("serve", f"zee/{GHOST}/rpc/define"),
    "serve hal info": ("serve", f"zee/{GHOST}/hal/info"),
    "serve recorder": ("serve", "zee/@recorder/status"),
    "alive hal": ("token", f"zee/{GHOST}/alive/hal"),
    "alive commander": ("token", f"zee/{GHOST}/alive/commander"),
    "alive extractor": ("token", f"zee/{GHOST}/alive/extractor"),
}
# The roles, as the issue states them: each may do its own operations and none of another's.
ALLOWED = {
    access.OPERATOR: set(),
    access.COMMANDER: {"put set-point", "put goal result", "serve grasp", "alive commander"},
    access.EXTRACTOR: {"put catalog", "serve define", "alive extractor"},
    access.RECORDER: {"serve recorder"},
    access.hal_user(GHOST): {"put state", "serve hal info", "alive hal"},
    access.HAL: {"put state", "put another hand's state", "serve hal info", "alive hal"},
    access.OWNER: set(PROBES),
}
# Plain zenoh and json, as any program holding one role's credentials would be: it does every probe, says
# "ready", and holds its queryables and tokens until its stdin closes.
RAW_ROLE = """
import json, os, sys, time, zenoh
user, probes = os.environ["ROLE_USER"], json.loads(os.environ["PROBES"])
conf = {"mode": "client", "connect": {"endpoints": [os.environ["ENDPOINT"]]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": os.environ["ROLE_PASSWORD"]}}}}
with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as s:
    held = []
    for kind, key in probes.values():
        if kind == "serve":
            held.append(s.declare_queryable(key, lambda q: q.reply(q.key_expr, user)))
        elif kind == "token":
            held.append(s.liveliness().declare_token(key))
    time.sleep(0.5)
    for _ in range(3):
        for kind, key in probes.values():
            if kind == "put":
                s.put(key, user)
        time.sleep(0.1)
    print("ready", flush=True)
    sys.stdin.read()
    for h in held:
        h.undeclare()
"""


@pytest.fixture(scope="module")
def embedded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    """`zee up`'s stack: its seed a router holding each session to its role."""
    with Stack(bus.free_port(), log_dir=tmp_path_factory.mktemp("embedded"), hands=[HAND, GHOST]) as stack:
        stack.extractor(SOURCE)
        stack.commander()
        stack.hal_dummy(SOURCE)
        stack.wait_ready(HAND, 60)
        yield stack


def probe(stack: Stack, user: str) -> set[str]:
    """The probes a raw zenoh process holding ``user``'s credentials got through the seed."""
    assert stack.session is not None
    session = stack.session  # the seed's own session: it sees what the router let in
    puts: set[str] = set()
    subs = [session.declare_subscriber(key, lambda s: s.payload.to_string() == user and puts.add(str(s.key_expr)))
            for kind, key in PROBES.values() if kind == "put"]
    env = {**os.environ, "ROLE_USER": user, "ROLE_PASSWORD": credentials.installation(user=user).password,
           "ENDPOINT": bus.loopback(stack.port), "PROBES": json.dumps(PROBES)}
    raw = subprocess.Popen([sys.executable, "-c", RAW_ROLE], env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           text=True)
    try:
        assert raw.stdout is not None and raw.stdout.readline().strip() == "ready", f"{user}: {raw.wait(10)}"
        time.sleep(0.3)
        done = set()
        for name, (kind, key) in PROBES.items():
            if kind == "put":
                got = key in puts
            elif kind == "serve":
                got = any(r.ok is not None and r.ok.payload.to_string() == user
                          for r in session.get(key, timeout=1.0, target=zenoh.QueryTarget.ALL))
            else:
                got = any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0))
            if got:
                done.add(name)
        return done
    finally:
        for sub in subs:
            sub.undeclare()
        assert raw.stdin is not None
        raw.stdin.close()
        raw.wait(10)


@pytest.mark.parametrize("user", list(ALLOWED))
def test_in_the_embedded_mesh_a_role_can_do_its_own_operations_only(embedded: Stack, user: str) -> None:
    assert probe(embedded, user) == ALLOWED[user]


def test_the_embedded_mesh_runs_under_its_roles(embedded: Stack) -> None:
    # Every service of the stack presents its own role's user, and the stack works: an operator (what the
    # client commands present) sends a goal that moves the hand; a define goes through the extractor.
    assert {name: service.user for name, service in embedded.services.items()} == {
        "extractor": access.EXTRACTOR, "commander": access.COMMANDER, f"hal_dummy:{HAND}": access.hal_user(HAND)}
    assert embedded.hal_user(f"{NOBODY}=a.urdf") == access.HAL  # a hand the seed was not told about
    conf = credentials.secure(bus.client_config([bus.loopback(embedded.port)]),
                              credentials.installation(user=access.OPERATOR))
    with bus.open_session(conf) as operator, HandClient(operator, HAND) as client:
        result = client.grasp(GraspGoal("trig", ["index"], closure=80.0), timeout=30)
        assert result is not None and result.status == GoalStatus.SUCCEEDED, result
        assert result.positions["index_mcp"] > 0.1
        client.grasp(GraspGoal("trig", ["index"], closure=0.0), timeout=30)
        keys = bus.KeySpace().hand(HAND)
        described = bus.call(operator, keys.rpc("describe"), DescribeRequest("trig"), Described, timeout=10)
        assert described.actions


def test_a_hal_started_by_hand_joins_the_embedded_mesh_as_a_hal(embedded: Stack, tmp_path: Path) -> None:
    # `zee hal-dummy` presents the `hal` user (a HAL of any hand) unless ZEE_USER says otherwise: it may serve
    # a hand the seed was not told about, and nothing else (the matrix above).
    assert [access.role_of(m) for m in ("services.hal_dummy.service", "services.hal_robotiq.service",
                                        "services.commander.service", "services.extractor.service",
                                        "zee.recorder", "zee.cli")] == [
        access.HAL, access.HAL, access.COMMANDER, access.EXTRACTOR, access.RECORDER, access.OWNER]
    env = {k: v for k, v in os.environ.items()
           if k not in (bus.ENV_CONNECT, bus.ENV_MODE, bus.ENV_LISTEN, bus.ENV_AUTH, credentials.ENV_USER)}
    with open(tmp_path / "hal.log", "ab") as log:
        hal = subprocess.Popen([sys.executable, "-m", "zee.cli", "hal-dummy", f"{NOBODY}={FILES[0]},{FILES[1]}",
                                "--port", str(embedded.port)], env=env, stdout=log, stderr=log)
    try:
        embedded.wait_ready(NOBODY, 60, services=("hal",))
        assert embedded.session is not None
        states = StateWatch(embedded.session, NOBODY)
        try:
            states.wait(lambda _s: states.count > 10, 10, "states of the HAL started by hand")
        finally:
            states.close()
    finally:
        hal.terminate()
        hal.wait(10)
