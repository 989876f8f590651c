"""The embedded deployment: extractor, commander and HALs as separate processes on a loopback mesh.

This process opens the seed session on `port`, a Zenoh router that authenticates every session and enforces
the access-control roles of :mod:`zee.access`; each service is started as a Zenoh client of it
(`ZEE_CONNECT`, `ZEE_MODE=client`) presenting the user of its role (`ZEE_USER`): the extractor may not publish
set-points, a HAL may publish only its own hand's state, and so on. Used by `zee up`, `zee demo`, the
integration tests and the benchmarks, so all of them run the stack the same way.

Each service runs in a process group of its own (a terminal's Ctrl-C reaches this process only, which then
stops them in order) and dies with this process (:mod:`zee.lifecycle`), even after a `kill -9` of it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from schemas.messages import HandState
from zee import access, bus, credentials, lifecycle
from zee.lifecycle import ENV_PARENT_FD

STOP_GRACE_S = 1.5  # a service that did not stop this long after SIGTERM is killed


def _xdg(variable: str, default: str) -> Path:
    return Path(os.environ.get(variable) or Path.home() / default) / "zee"


def default_catalog_dir() -> Path:
    """Where `zee up` and `zee demo` keep catalogs and custom actions: ``$XDG_DATA_HOME/zee/catalogs``
    (``~/.local/share/zee/catalogs``)."""
    return _xdg("XDG_DATA_HOME", ".local/share") / "catalogs"


def default_log_dir() -> Path:
    """Where `zee up` and `zee demo` write each service's log: ``$XDG_STATE_HOME/zee/logs``
    (``~/.local/state/zee/logs``)."""
    return _xdg("XDG_STATE_HOME", ".local/state") / "logs"


@dataclass
class Service:
    name: str
    module: str
    args: list[str]
    user: str = access.OWNER  # the user (role) it presents to the seed
    process: subprocess.Popen[bytes] | None = None
    stopped: bool = False  # stopped on purpose: its exit is not a failure


@dataclass
class Stack:
    """Start with `with Stack(port) as stack: stack.add(...)`; every process is stopped on exit."""

    port: int = bus.DEFAULT_PORT
    log_dir: Path | None = None  # service output goes to <log_dir>/<name>.log, else inherited
    env: dict[str, str] = field(default_factory=dict)
    services: dict[str, Service] = field(default_factory=dict)
    session: zenoh.Session | None = None
    stop_event: threading.Event | None = None  # set (by a signal): waits end with KeyboardInterrupt
    listen: list[str] = field(default_factory=list)  # more endpoints for the seed (--listen of `zee up`)
    connect: list[str] = field(default_factory=list)  # routers or peers the seed joins (--connect)
    # Hands whose HALs get a user of their own (hal-<hand>: only that hand's keys); others present `hal`.
    hands: list[str] = field(default_factory=list)
    _exit: ExitStack = field(default_factory=ExitStack)
    _parent_pipe: tuple[int, int] | None = None

    def __enter__(self) -> Stack:
        credentials.ensure_users([access.hal_user(h) for h in self.hands])  # before the seed reads the file
        config = bus.embedded_config(self.port, seed=True, listen=self.listen, connect=self.connect)
        # A router, so that it can hold each session to its role: zenoh 1.10's user/password check is done
        # by the side that accepts a connection, so only the seed knows who its clients are.
        config["mode"] = "router"
        root = bus.KeySpace.from_env({**os.environ, **self.env}).base
        config["access_control"] = access.access_control(self.hands, root=root, owner=access.OWNER,
                                                         any_hal=access.HAL)
        self.session = self._exit.enter_context(bus.open_session(config))
        self._parent_pipe = os.pipe()  # children hold the read end: EOF tells them this process died
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.stop_all()
        finally:
            if self._parent_pipe is not None:
                for fd in self._parent_pipe:
                    os.close(fd)
                self._parent_pipe = None
            self._exit.close()

    def child_env(self, user: str = access.OWNER) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in ("ZEE_LISTEN", "ZEE_ZENOH_CONFIG", "ZEE_MODE")}
        # The seed requires this installation's credentials: the services present them (ZEE_AUTH), each as
        # the user of its role. They join as Zenoh clients of the seed, which routes for them and outlives
        # them: with user/password authentication, zenoh 1.10 peers that gossip their way to a full mesh
        # miss a peer-to-peer link in about one start in ten (measured: 4 of 25 five-peer meshes lost
        # deliveries; 0 of 25 as clients).
        env.update({credentials.ENV_USER: user}, **self.env)
        env.update(ZEE_CONNECT=bus.loopback(self.port), ZEE_MODE="client", ZEE_AUTH="1", PYTHONUNBUFFERED="1")
        return env

    def hal_user(self, hand: str) -> str:
        """The user the HAL of ``hand`` (an id, or ``HAND=URDF,SRDF``) presents."""
        hand = hand.partition("=")[0]
        return access.hal_user(hand) if hand in self.hands else access.HAL

    def add(self, name: str, module: str, args: Sequence[str] = (), user: str | None = None) -> Service:
        """Start `python -m module args` as service `name` (replacing a stopped one of that name), presenting
        ``user`` to the seed (default: the role of ``module``, :func:`zee.access.role_of`)."""
        self._check_stop()  # nothing new starts once a stop was asked for
        user = user or access.role_of(module)
        service = Service(name, module, list(args), user)
        command = [sys.executable, "-m", "zee.lifecycle", module, *service.args]
        env = self.child_env(user)
        pass_fds: tuple[int, ...] = ()
        if self._parent_pipe is not None:
            env[ENV_PARENT_FD] = str(self._parent_pipe[0])
            pass_fds = (self._parent_pipe[0],)
        options = {"env": env, "pass_fds": pass_fds, "process_group": 0}
        if self.log_dir is None:
            service.process = subprocess.Popen(command, **options)  # type: ignore[call-overload]
        else:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            with open(self.log_dir / f"{name}.log", "ab") as output:  # the child keeps its own copy
                service.process = subprocess.Popen(command, stdout=output, stderr=output,  # type: ignore[call-overload]
                                                   **options)
        self.services[name] = service
        return service

    def extractor(self, *hands: str, catalogs: Path | None = None, name: str = "extractor",
                  options: Sequence[str] = ()) -> Service:
        """`options`: more arguments for the service (e.g. the hand-input options)."""
        options = [*(["--catalogs", str(catalogs)] if catalogs else []), *options]
        return self.add(name, "services.extractor.service", [*hands, *options])

    def commander(self, name: str = "commander", *, rt_priority: int = 0) -> Service:
        return self.add(name, "services.commander.service", ["--rt-priority", str(rt_priority)] if rt_priority else [])

    def hal_dummy(self, hand: str, *, obstacle: str | None = None, rate: float | None = None,
                  name: str | None = None, options: Sequence[str] = ()) -> Service:
        args = [hand, *(["--object", obstacle] if obstacle else []), *(["--rate", str(rate)] if rate else []),
                *options]
        return self.add(name or f"hal_dummy:{hand.partition('=')[0]}", "services.hal_dummy.service", args,
                        self.hal_user(hand))

    def hal_mujoco(self, hand: str, *, scene: str | None = None, speed: float | None = None,
                   rate: float | None = None, name: str | None = None, options: Sequence[str] = ()) -> Service:
        args = [hand, *(["--scene", scene] if scene else []), *(["--speed", str(speed)] if speed else []),
                *(["--rate", str(rate)] if rate else []), *options]
        return self.add(name or f"hal_mujoco:{hand.partition('=')[0]}", "services.hal_mujoco.service", args,
                        self.hal_user(hand))

    def robotiq_emulator(self, *, rtu: Path | None = None, tcp: str | None = None, model: str = "2f85",
                         object_width: float | None = None, name: str = "robotiq-emulator") -> Service:
        """A virtual Robotiq 2F on a pseudo terminal (``rtu``: the symlink to make) and/or Modbus TCP (HOST:PORT)."""
        args = [*(["--rtu", str(rtu)] if rtu else []), *(["--tcp", tcp] if tcp else []), "--model", model,
                *(["--object-width", str(object_width)] if object_width else [])]
        return self.add(name, "services.hal_robotiq.emulator", args)

    def hal_robotiq(self, hand: str, *, port: Path | None = None, tcp: str | None = None, model: str = "2f85",
                    name: str | None = None, extra: Sequence[str] = ()) -> Service:
        """hal_robotiq for ``hand`` (HAND=URDF,SRDF) on a serial device ``port`` or a Modbus TCP endpoint."""
        args = [hand, *(["--port", str(port)] if port else ["--tcp", str(tcp)]), "--model", model, *extra]
        return self.add(name or f"hal_robotiq:{hand.partition('=')[0]}", "services.hal_robotiq.service", args,
                        self.hal_user(hand))

    def recorder(self, output: Path, name: str = "recorder", timeout: float = 20.0) -> Service:
        """Record all traffic to `output` (a .mcap file or a directory); returns once it records."""
        service = self.add(name, "zee.recorder", ["record", "-o", str(output)])
        assert self.session is not None
        deadline = time.monotonic() + timeout
        while not list(self.session.get(bus.KeySpace().recorder("status"), timeout=0.5)):
            self._check_alive()
            self._check_stop()
            if time.monotonic() > deadline:
                raise TimeoutError(f"the recorder did not start within {timeout:g} s")
            time.sleep(0.1)
        return service

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        service = self.services[name]
        assert service.process is not None
        service.stopped = True
        service.process.send_signal(sig)
        service.process.wait(10)

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        self.services[name].stopped = True
        process = self.services[name].process
        if process is None or process.poll() is not None:
            return None if process is None else process.returncode
        return lifecycle.stop(process, grace=timeout)

    def stop_all(self, grace: float = STOP_GRACE_S) -> None:
        """SIGTERM every service at once, then the recorder (last, so that it keeps what the others say
        while they stop); whatever did not exit within ``grace`` of its SIGTERM is killed."""
        for group in ([n for n in self.services if n != "recorder"], [n for n in self.services if n == "recorder"]):
            running = []
            for name in group:
                service = self.services[name]
                service.stopped = True
                if service.process is not None and service.process.poll() is None:
                    service.process.send_signal(signal.SIGTERM)
                    running.append(service.process)
            deadline = time.monotonic() + grace
            for process in running:
                lifecycle.reap(process, max(deadline - time.monotonic(), 0.01))

    def wait_ready(self, hand: str, timeout: float = 30.0, services: Sequence[str] = ("hal", "commander")) -> None:
        """Block until `hand` has every named service alive (liveliness), or raise TimeoutError; a service
        that exits meanwhile raises RuntimeError naming it, and :attr:`stop_event` KeyboardInterrupt."""
        assert self.session is not None
        keys = bus.KeySpace().hand(hand)
        alive: set[str] = set()
        changed = threading.Event()

        def on_token(sample: zenoh.Sample) -> None:
            (alive.add if sample.kind == zenoh.SampleKind.PUT else alive.discard)(str(sample.key_expr))
            changed.set()

        subscriber = self.session.liveliness().declare_subscriber(keys.alive_any, on_token, history=True)
        try:
            deadline = time.monotonic() + timeout
            while (missing := [s for s in services if keys.alive(s) not in alive]):
                self._check_alive()
                self._check_stop()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"hand {hand}: {', '.join(missing)} not alive after {timeout:g} s")
                changed.wait(0.05)
                changed.clear()
        finally:
            subscriber.undeclare()

    def wait_controllable(self, hand: str, timeout: float = 30.0, steady: float = 0.5) -> None:
        """Block until the HAL of `hand` has published states without a fatal fault for `steady` seconds
        (e.g. a gripper that has finished activating), or raise TimeoutError. One good state is not enough:
        a HAL's first states can come before its activation has even begun."""
        assert self.session is not None
        ok_since: list[float | None] = [None]

        def on_state(state: HandState, _sample: zenoh.Sample) -> None:
            good = bool(state.names) and not any(f.fatal for f in state.faults)
            if not good:
                ok_since[0] = None
            elif ok_since[0] is None:
                ok_since[0] = time.monotonic()

        sub = bus.TypedSubscriber(self.session, bus.KeySpace().hand(hand).state, HandState, on_state)
        try:
            deadline = time.monotonic() + timeout
            while (since := ok_since[0]) is None or time.monotonic() - since < steady:
                self._check_alive()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"hand {hand}: the HAL still reports a fatal fault after {timeout:g} s")
                time.sleep(0.05)
        finally:
            sub.close()

    def supervise(self) -> str | None:
        """Until :attr:`stop_event` is set (returns None) or a service exits (returns why, naming it)."""
        assert self.stop_event is not None
        while not self.stop_event.wait(0.1):
            if (why := self.died()) is not None:
                return why
        return None

    def died(self) -> str | None:
        """Why a service that was not stopped on purpose has exited, or None while all run."""
        for service in self.services.values():
            if not service.stopped and service.process is not None and service.process.poll() is not None:
                code = service.process.returncode
                how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
                if code < 0 and -code in signal.valid_signals():
                    how = f"was killed by {signal.Signals(-code).name}"
                log = f" (its log: {self.log_dir / (service.name + '.log')})" if self.log_dir else ""
                return f"service {service.name} {how}{log}"
        return None

    def _check_alive(self) -> None:
        if (why := self.died()) is not None:
            raise RuntimeError(why)

    def _check_stop(self) -> None:
        if self.stop_event is not None and self.stop_event.is_set():
            raise KeyboardInterrupt
