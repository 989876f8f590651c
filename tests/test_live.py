"""Commands against a live stack, each a fresh OS process, as a user runs them: discovery, signals, stray
services, persistence and JSON clients (issue #13).

The stack is a real `zee up` process (extractor, commander and hal_dummy as its children) on a free
port, with its catalog and log directories in a temporary XDG home.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import stat
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from zee import bus

pytestmark = pytest.mark.timeout(900)

HAND = "five_finger"
# Invocations per command. Issue #13's contract is 50 of each (250 fresh processes, ~4 min): the acceptance run,
# `ZEE_LIVE_RUNS=50 python -m pytest tests/test_live.py`. The default run makes 10 of each: every invocation is a
# new process discovering the same stack the same way, so 50 first-time discoveries already catch a race that
# shows once in tens, and the other 200 cost 3 minutes of the suite for the same code path.
RUNS = int(os.environ.get("ZEE_LIVE_RUNS", "10"))
GONE_S = 2.0  # every child of a stopped or killed `zee up` is gone within this


def environment(home: Path, tag: str) -> dict[str, str]:
    session = ("ZEE_CONNECT", "ZEE_LISTEN", "ZEE_MODE", "ZEE_ZENOH_CONFIG", "ZEE_PREFIX", "ZEE_AUTH")
    env = {k: v for k, v in os.environ.items() if k not in session}  # credentials and state stay the test run's
    env.update(XDG_DATA_HOME=str(home / "data"), XDG_STATE_HOME=str(home / "state"), ZEE_TEST_TAG=tag,
               PYTHONUNBUFFERED="1")
    return env


def tagged(tag: str) -> set[int]:
    """Every live process started under ``tag`` (the variable is inherited by all of `zee up`'s children)."""
    needle = f"ZEE_TEST_TAG={tag}".encode()
    found = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            if needle not in Path(f"/proc/{entry}/environ").read_bytes().split(b"\0"):
                continue
            state = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            found.add(int(entry))
    return found


def wait_gone(tag: str, timeout: float, but: int | None = None) -> set[int]:
    """The processes of ``tag`` (but ``but``) still running after ``timeout``."""
    deadline = time.monotonic() + timeout
    while (left := tagged(tag) - {but}) and time.monotonic() < deadline:
        time.sleep(0.02)
    return left


class Up:
    """A `zee up` process; its stderr is collected line by line."""

    def __init__(self, port: int, home: Path, *args: str, tag: str | None = None) -> None:
        self.port = port
        self.tag = tag or uuid.uuid4().hex
        self.env = environment(home, self.tag)
        self.lines: list[str] = []
        self.ready = threading.Event()
        self.started = time.monotonic()
        self.process = subprocess.Popen(
            [sys.executable, "-m", "zee.cli", "up", "--port", str(port), "--no-record", *args],
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.process.stderr is not None
        for line in self.process.stderr:
            self.lines.append(line)
            if "is ready" in line:
                self.ready.set()

    def wait_ready(self, timeout: float = 120.0) -> float:
        assert self.ready.wait(timeout), "".join(self.lines)
        return time.monotonic() - self.started

    def stop(self, sig: int = signal.SIGINT) -> int:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        return self.process.wait(30)

    @property
    def output(self) -> str:
        return "".join(self.lines)


def zee(up: Up, *args: str, timeout: float = 60.0, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zee.cli", *args, "--port", str(up.port)], env=env or up.env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("home")


@pytest.fixture(scope="module")
def up(home: Path) -> Iterator[Up]:
    stack = Up(bus.free_port(), home)
    stack.wait_ready()
    yield stack
    stack.stop()
    assert not wait_gone(stack.tag, 10)


def definition_file(directory: Path, name: str, closure: float = 40.0) -> Path:
    path = directory / f"{name}.yaml"
    path.write_text(textwrap.dedent(f"""\
        actions:
        - kind: timed
          name: {name}
          steps:
          - {{action: trig, elements: [index], closure: {closure}}}
        """))
    return path


# ------------------------------------------------------------------------------------ discovery


def commands(directory: Path, run: int) -> dict[str, list[str]]:
    """One invocation of each client command (a new definition name per run: define is not idempotent)."""
    return {
        "describe": ["describe", HAND, "trig", "--elements", "index"],
        "define": ["define", HAND, str(definition_file(directory, f"wave{run}"))],
        "health": ["health", "--service", "hal", "--hand", HAND, "--timeout", "5"],
        "grasp": ["grasp", HAND, "trig", "--elements", "index", "--closure", str(10 + run % 50), "--timeout", "30"],
        "actions": ["actions", HAND, "--json"],
    }


def check(name: str, result: subprocess.CompletedProcess) -> bool:
    if result.returncode != 0:
        return False
    if name == "describe":
        return json.loads(result.stdout)[0]["name"] == "trig"
    if name == "define":
        return "defined timed" in result.stdout and "(persisted)" in result.stdout
    if name == "health":
        return "alive" in result.stderr and "NOT" not in result.stderr
    if name == "grasp":
        return result.stdout.startswith("succeeded")
    return any(row["name"] == "trig" and row["elements"] == ["index"] for row in json.loads(result.stdout))


@pytest.mark.process
def test_every_client_command_works_first_time_against_a_running_stack(up: Up, tmp_path: Path) -> None:
    """Each command RUNS times in a row, each a fresh process started as the previous one ended."""
    failures: dict[str, list[str]] = {}
    started = time.monotonic()
    for run in range(RUNS):
        for name, args in commands(tmp_path, run).items():
            result = zee(up, *args)
            if not check(name, result):
                failures.setdefault(name, []).append(f"run {run}: rc {result.returncode} {result.stderr[-300:]}")
    seconds = time.monotonic() - started
    print(f"{5 * RUNS} invocations in {seconds:.1f} s ({seconds / (5 * RUNS):.2f} s each)")
    assert not failures, failures


@pytest.mark.process
def test_commands_work_right_after_up_says_ready(tmp_path: Path) -> None:
    """A fresh `zee up`, and the moment it says ready, every command once: several restarts."""
    failures: list[str] = []
    for restart in range(3):
        stack = Up(bus.free_port(), tmp_path)
        try:
            stack.wait_ready()
            for name, args in commands(tmp_path, restart).items():
                result = zee(stack, *args)
                if not check(name, result):
                    failures.append(f"restart {restart} {name}: rc {result.returncode} {result.stderr[-300:]}")
        finally:
            stack.stop()
        assert not wait_gone(stack.tag, 10)
    assert not failures, failures


@pytest.mark.process
def test_unreachable_and_refused_have_their_exit_codes_and_say_what_was_awaited(up: Up) -> None:
    missing = zee(up, "grasp", "nohand", "trig", "--elements", "index", "--closure", "5", "--timeout", "1")
    assert missing.returncode == 4
    assert f"no commander for nohand after 1.0 s — is `zee up` running? endpoint tcp/127.0.0.1:{up.port}" \
        in missing.stderr
    refused = zee(up, "grasp", HAND, "nope", "--closure", "5")
    assert refused.returncode == 3 and "unknown_action" in refused.stderr
    nobody = zee(up, "describe", HAND, "trig", "--timeout", "1", env={**up.env, "ZEE_CONNECT": "tcp/127.0.0.1:1"})
    assert nobody.returncode == 4 and "no extractor for five_finger" in nobody.stderr
    client = zee(up, "describe", HAND, "trig", "--timeout", "1", "--mode", "client", "--connect", "tcp/127.0.0.1:1")
    # A client session cannot even open without the peer it connects to: unreachable too, saying where.
    assert client.returncode == 4 and "nothing answers on the endpoint tcp/127.0.0.1:1" in client.stderr


# ------------------------------------------------------------------------------------ lifecycle


@pytest.mark.process
def test_sigint_at_any_moment_of_start_up_leaves_no_service(tmp_path: Path) -> None:
    probe = Up(bus.free_port(), tmp_path)
    ready_s = probe.wait_ready()
    probe.stop()
    assert not wait_gone(probe.tag, 10)
    rng = random.Random(13)
    for moment in sorted(rng.uniform(0.0, ready_s) for _ in range(10)):
        stack = Up(bus.free_port(), tmp_path)
        time.sleep(max(moment - (time.monotonic() - stack.started), 0.0))
        stack.process.send_signal(signal.SIGINT)
        left = wait_gone(stack.tag, GONE_S, but=stack.process.pid)
        assert not left, f"SIGINT at {moment:.2f} s: still running {left}\n{stack.output}"
        # 130 from main; -SIGINT while Python was still importing zee (nothing had started then)
        assert stack.process.wait(5) in (0, 130, -signal.SIGINT), stack.output
        assert "exited with code" not in stack.output, stack.output


@pytest.mark.process
def test_a_killed_up_takes_its_services_with_it(tmp_path: Path) -> None:
    stack = Up(bus.free_port(), tmp_path)
    stack.wait_ready()
    assert len(tagged(stack.tag)) >= 4  # zee up and its three services
    stack.process.kill()
    assert not wait_gone(stack.tag, GONE_S)


@pytest.mark.process
def test_up_exits_naming_a_service_that_died(tmp_path: Path) -> None:
    stack = Up(bus.free_port(), tmp_path)
    stack.wait_ready()
    children = tagged(stack.tag) - {stack.process.pid}
    commander = next(pid for pid in children if b"services.commander" in Path(f"/proc/{pid}/cmdline").read_bytes())
    os.kill(commander, signal.SIGKILL)
    assert stack.process.wait(10) == 1
    assert "service commander was killed by SIGKILL" in stack.output
    assert not wait_gone(stack.tag, GONE_S)


@pytest.mark.process
def test_a_second_stack_or_service_for_a_live_hand_is_refused_naming_it(up: Up) -> None:
    second = subprocess.run([sys.executable, "-m", "zee.cli", "up", "--port", str(up.port), "--no-record"],
                            env=up.env, capture_output=True, text=True, timeout=60)
    assert second.returncode == 2
    assert f"hand {HAND} is already up on tcp/127.0.0.1:{up.port}" in second.stderr
    hal = zee(up, "hal-dummy", HAND)
    assert hal.returncode == 2 and f"hand {HAND} already has a dummy HAL" in hal.stderr
    assert zee(up, "health", "--service", "hal", "--hand", HAND).returncode == 0  # the first is untouched


@pytest.mark.process
def test_a_busy_port_is_one_line_naming_it_and_the_flag(up: Up, tmp_path: Path) -> None:
    result = subprocess.run([sys.executable, "-m", "zee.cli", "record", "-o", str(tmp_path / "r.mcap"),
                             "--listen", f"tcp/127.0.0.1:{up.port}", "--duration", "1"],
                            env=up.env, capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    line = result.stderr.strip()
    assert "\n" not in line and f"tcp/127.0.0.1:{up.port} is already in use" in line and "--port" in line
    with socket.socket() as other:  # something that is not Zenoh holds the port
        other.bind(("127.0.0.1", 0))
        other.listen()
        port = other.getsockname()[1]
        started = time.monotonic()
        result = subprocess.run([sys.executable, "-m", "zee.cli", "up", "--port", str(port), "--no-record"],
                                env=up.env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and time.monotonic() - started < 20
    assert result.stderr.strip() == (f"zee: error: tcp/127.0.0.1:{port} is already in use (another `zee up`, zee "
                                     "service or Zenoh router?): choose another with --port N, or --listen ENDPOINT")


# ------------------------------------------------------------------------------------ custom actions


@pytest.mark.process
def test_definitions_persist_under_plain_up_and_can_be_replaced_and_removed(tmp_path: Path) -> None:
    port = bus.free_port()
    old_umask = os.umask(0o022)
    try:
        stack = Up(port, tmp_path)
        stack.wait_ready()
        try:
            assert zee(stack, "define", HAND, str(definition_file(tmp_path, "keep", 40))).returncode == 0
            again = zee(stack, "define", HAND, str(definition_file(tmp_path, "keep", 60)))
            assert again.returncode == 3 and "exists" in again.stderr
        finally:
            stack.stop()
        assert not wait_gone(stack.tag, 10)
        actions = tmp_path / "data" / "zee" / "catalogs" / f"{HAND}.actions.yaml"
        assert stat.S_IMODE(actions.stat().st_mode) == 0o644  # the umask's, not 0600
        stack = Up(port, tmp_path)
        stack.wait_ready()
        try:
            described = zee(stack, "describe", HAND, "keep")
            assert described.returncode == 0, described.stderr
            assert json.loads(described.stdout)[0]["steps"][0]["closure"] == 40
            replaced = zee(stack, "define", HAND, str(definition_file(tmp_path, "keep", 60)), "--replace")
            assert replaced.returncode == 0, replaced.stderr
            assert json.loads(zee(stack, "describe", HAND, "keep").stdout)[0]["steps"][0]["closure"] == 60
            assert zee(stack, "undefine", HAND, "keep").returncode == 0
            assert zee(stack, "describe", HAND, "keep").returncode == 1
            gone = zee(stack, "undefine", HAND, "keep")
            assert gone.returncode == 3 and "unknown_action" in gone.stderr
            primitive = zee(stack, "undefine", HAND, "trig")
            assert primitive.returncode == 3 and "primitive" in primitive.stderr
        finally:
            stack.stop()
        assert "keep" not in actions.read_text()
    finally:
        os.umask(old_umask)


# ------------------------------------------------------------------------------------ JSON clients

RAW_CLIENT = """
import json, sys, threading, zenoh
port, hand, path = sys.argv[1], sys.argv[2], sys.argv[3]
conf = zenoh.Config.from_file(path)  # the client config `zee up` writes (the mesh's credentials)
conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))  # this test's stack
conf.insert_json5("mode", json.dumps("client"))  # routed by the seed: no wait to be linked to each peer
conf.insert_json5("listen/endpoints", json.dumps([]))
with zenoh.open(conf) as s:
    grasp = s.declare_querier(f"zee/{hand}/rpc/grasp")
    done, feedback, result, other = threading.Event(), [], [], []
    def on_sample(sample):
        try:
            doc = json.loads(sample.payload.to_string())
        except ValueError as e:  # not JSON: the test fails on it
            doc = {"not json": str(sample.key_expr)}
        key = str(sample.key_expr)
        (result if key.endswith("/result") else feedback if key.endswith("/feedback") else other).append(doc)
        if key.endswith("/result"):
            done.set()
    sub = s.declare_subscriber(f"zee/{hand}/goal/**", on_sample)
    ready = threading.Event()
    listener = grasp.declare_matching_listener(lambda status: status.matching and ready.set())
    if grasp.matching_status.matching:
        ready.set()
    assert ready.wait(10), "no commander"
    goal = {"action": "trig", "elements": ["index"], "closure": 70}
    reply = next(iter(grasp.get(payload=json.dumps(goal), encoding=zenoh.Encoding.APPLICATION_JSON)))
    accepted = json.loads(reply.ok.payload.to_string())
    assert done.wait(30), "no result"
    fetched = [json.loads(r.ok.payload.to_string()) for r in
               s.get(f"zee/{hand}/goal/{accepted['goal_id']}/result", encoding=zenoh.Encoding.APPLICATION_JSON)]
    print(json.dumps({"accepted": accepted, "feedback": feedback, "result": result[0], "fetched": fetched,
                      "request": other,
                      "modules": sorted(m for m in ("zee", "msgpack", "msgspec") if m in sys.modules)}))
"""


@pytest.mark.process
def test_a_client_with_only_zenoh_and_json_reads_feedback_and_result(up: Up) -> None:
    from zee import credentials

    client_config = credentials.config_dir() / "zenoh-client.json5"
    result = subprocess.run([sys.executable, "-c", RAW_CLIENT, str(up.port), HAND, str(client_config)],
                            capture_output=True, text=True, timeout=60, env=up.env, cwd="/")
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["modules"] == []
    goal_id = out["accepted"]["goal_id"]
    assert out["result"]["goal_id"] == goal_id and out["result"]["status"] == "succeeded"
    assert out["feedback"] and all(f["goal_id"] == goal_id for f in out["feedback"])
    assert out["fetched"] == [out["result"]]
    assert all("not json" not in doc for doc in out["feedback"] + out["request"])  # the request too, for logs


@pytest.mark.process
def test_an_aperture_goal_tells_the_aperture_reached(up: Up) -> None:
    result = zee(up, "grasp", HAND, "pinch_tight", "--elements", "index", "thumb", "--aperture", "0.03", "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["aperture"] == pytest.approx(0.03, abs=0.002)
    closure = zee(up, "grasp", HAND, "pinch_tight", "--elements", "index", "thumb", "--closure", "0", "--json")
    assert json.loads(closure.stdout)["aperture"] is None  # asked by closure: no aperture claimed


# ------------------------------------------------------------------------------------ contracts without a stack


def test_grasp_goal_is_one_of_closure_or_aperture_in_code_and_schema() -> None:
    import msgspec
    from conftest import catalog

    from schemas.export import JSON_DIR
    from schemas.messages import GraspGoal
    from services.commander.core import HandController
    from zee.bus import RpcError
    from zee.hands import bundled
    from zee.model.hand import HandModel

    with pytest.raises(msgspec.ValidationError, match="exactly one"):
        msgspec.json.decode(b'{"action": "trig", "closure": 5, "aperture": 0.01}', type=GraspGoal)
    assert msgspec.json.decode(b'{"action": "wave"}', type=GraspGoal).closure is None  # a timed action's goal
    rule = json.loads((JSON_DIR / "GraspGoal.schema.json").read_text())["$defs"]["GraspGoal"]["not"]
    assert set(rule["required"]) == {"closure", "aperture"}
    model = HandModel(*bundled()[HAND])
    controller = HandController(model.info("ff"), catalog("bundled:five_finger", "ff"))
    with pytest.raises(RpcError) as neither:
        controller.plan(GraspGoal("trig", ["index"]))
    assert neither.value.code == "bad_request" and "give a closure" in neither.value.message


@pytest.mark.process
def test_version_and_bare_zee_print_what_a_user_looks_for() -> None:
    version = subprocess.run([sys.executable, "-m", "zee.cli", "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.startswith("zee ")
    bare = subprocess.run([sys.executable, "-m", "zee.cli"], capture_output=True, text=True, timeout=60)
    assert bare.returncode == 0 and "usage: zee" in bare.stdout and "exit codes" in bare.stdout


@pytest.mark.process
def test_a_standby_hal_takes_over_when_the_first_stops(tmp_path: Path) -> None:
    from zee.discovery import wait_alive
    from zee.stack import Stack

    with Stack(bus.free_port(), log_dir=tmp_path) as stack:
        assert stack.session is not None
        stack.extractor(HAND, catalogs=tmp_path)
        stack.commander()
        stack.hal_dummy(HAND, name="first")
        stack.wait_ready(HAND, 120)
        stack.hal_dummy(HAND, name="standby", options=["--standby"])
        log = tmp_path / "standby.log"
        deadline = time.monotonic() + 60
        while "standing by" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert "standing by" in log.read_text()  # it found the first and waits
        assert stack.services["standby"].process.poll() is None  # type: ignore[union-attr]
        stack.stop("first")
        key = bus.KeySpace().hand(HAND).alive("hal")
        assert wait_alive(stack.session, key, 10)
        assert "taking over" in (tmp_path / "standby.log").read_text()


@pytest.mark.process
def test_sigint_at_any_moment_of_view_start_up_stops_it(tmp_path: Path) -> None:
    env = environment(tmp_path, uuid.uuid4().hex)
    for moment in (0.5, 1.5, 3.0, 6.0):
        err = tmp_path / f"view-{moment}.err"  # a file, not a pipe nobody reads while waiting: a full pipe blocks exit
        with err.open("w") as stderr:
            view = subprocess.Popen([sys.executable, "-m", "zee.cli", "view", "--port", str(bus.free_port()),
                                     "--http-port", str(bus.free_port())], env=env, stdout=subprocess.DEVNULL,
                                    stderr=stderr, text=True)
            time.sleep(moment)
            view.send_signal(signal.SIGINT)
            sent = time.monotonic()
            try:
                code = view.wait(10)
            except subprocess.TimeoutExpired:
                view.kill()
                raise AssertionError(f"SIGINT at {moment} s: still running 10 s later; stderr: "
                                     f"{err.read_text()[-2000:]}") from None
        # Its own exit's work (closing a session, the interpreter's teardown) on a loaded machine: 2.27 s under
        # two CPU hogs, where the children of `zee up` (GONE_S) only have to be gone.
        assert time.monotonic() - sent < 2 * GONE_S, f"SIGINT at {moment} s"
        assert code in (0, 130, -signal.SIGINT), err.read_text()[-2000:]


@pytest.mark.process
def test_ctrl_c_while_the_cli_is_still_importing_exits_130_quietly(tmp_path: Path) -> None:
    # The `zee` command's entry point (zee/__main__.py, also `python -m zee`). How long the import takes is
    # measured here, so that the interrupts land inside it whatever the machine's load.
    env = environment(tmp_path, uuid.uuid4().hex)
    importing = math.inf
    for _ in range(3):  # the warm figure: the first import in a fresh clone also compiles every module
        start = time.monotonic()
        subprocess.run([sys.executable, "-c", "import zee.cli"], env=env, check=True, timeout=60)
        importing = min(importing, time.monotonic() - start)
    codes = []
    for fraction in (0.5, 0.6, 0.7, 0.8, 0.9):
        process = subprocess.Popen([sys.executable, "-m", "zee", "ls", "--port", str(bus.free_port())], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(importing * fraction)
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=30)
        assert "Traceback" not in err, (fraction, err[-2000:])
        codes.append(process.returncode)
    # 130 from the import or from the command; killed by the signal itself before Python handles it.
    assert set(codes) <= {130, -signal.SIGINT}, codes
    assert 130 in codes, codes


# A Ctrl-C the interpreter cannot raise: it lands in a weakref callback of the import machinery (the one dropping a
# module lock; CI hit it once in five interrupts). Raised there on purpose, before `zee.cli` is imported.
LOST_INTERRUPT = """
import builtins, sys, weakref
import zee.__main__

class Lock:
    pass

def interrupt(_):
    raise KeyboardInterrupt

real_import = builtins.__import__

def importing(name, *args, **kwargs):
    if name == "zee.cli":
        lock = Lock()
        dropped = weakref.ref(lock, interrupt)
        del lock
    return real_import(name, *args, **kwargs)

builtins.__import__ = importing
sys.argv = ["zee", "--help"]
sys.exit(zee.__main__.main())
"""


@pytest.mark.process
def test_ctrl_c_lost_in_an_import_callback_still_exits_130_quietly(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", LOST_INTERRUPT], env=environment(tmp_path, uuid.uuid4().hex),
                          capture_output=True, text=True, timeout=60)
    assert (done.returncode, done.stderr, done.stdout) == (130, "", "")
