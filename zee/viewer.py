"""`zee view`: every hand alive on the key space, in 3D in a web page, at its live state, with its catalog.

The page is served on localhost by viser (a three.js client driven from Python over a websocket). The viewer is
an ordinary Zenoh participant: it watches the HALs' liveliness tokens (`zee/*/alive/hal`), the latched models
and catalogs (`zee/*/model`, `zee/*/catalog`) and the state streams (`zee/*/state`), and commands hands through
the commander's `rpc/grasp` like any client. Geometry is not on the bus, so the hands to draw are named with
`--hand ID=URDF,SRDF` (or a bundled hand's name), as for the services; a hand that is alive but not named is
still listed and can be commanded, only not drawn.

The 3D hand is the same collision geometry `zee render` draws (zee.render.hand_meshes, big meshes decimated),
one viser mesh per collision geometry, placed by pinocchio from the measured joint positions. Each hand is
turned so that its fingers point up (+z) and its palm faces the initial camera, with the view `zee render`
picks, and hands stand side by side along x. State arrives at the HAL's rate (500 Hz for hal_dummy); the page is
updated at most `FRAME_HZ` times a second, and only when the hand moved, so an idle hand costs no traffic.

Over the ~400-line guide on purpose: one page and the one Zenoh participant behind it, sharing its hands' state.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import zenoh

from schemas.catalog import ActionCatalog
from schemas.hand import HandInfo
from schemas.messages import GoalFeedback, GoalStatus, GraspGoal, HandState
from zee import bus
from zee.cliargs import add_session_arguments, open_session_from_args
from zee.errors import ZeeError
from zee.exitcodes import run_command
from zee.keys import CATALOG, MODEL, STATE
from zee.model.handinput import HandOptions
from zee.render import HandPoser, choose_view, kind_of

# viser, pinocchio, the hand model and the client are imported where they are used, so that listing `view`
# among the CLI's subcommands costs nothing, and zee works without viser installed until `zee view` runs.
if TYPE_CHECKING:
    import viser

    from schemas.catalog import AnyAction
    from zee.catalog.source import HandSource
    from zee.client import HandClient
    from zee.model.hand import HandModel

log = logging.getLogger("zee.viewer")

FRAME_HZ = 25.0  # page updates per second at most
STATUS_HZ = 2.0  # status text refreshes per second
VIEW_BUDGET = 20_000  # triangles per hand sent to the browser
GOAL_TIMEOUT_S = 120.0
BODY_RGB = (172, 179, 191)
TIP_RGB = (247, 140, 31)
OK_STATUSES = (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT)


def _wxyz(rotation: np.ndarray) -> tuple[float, float, float, float]:
    import pinocchio as pin

    q = pin.Quaternion(np.ascontiguousarray(rotation))
    q.normalize()
    return (float(q.w), float(q.x), float(q.y), float(q.z))


def action_label(action: AnyAction) -> str:
    """Button text of an action: what `zee grasp` would be told (name and elements)."""
    return f"{action.name} · {' + '.join(action.elements)}"


# ============================================================================================ 3D scene


class HandScene:
    """One hand's geometry in the page, posed from its measured joint positions."""

    def __init__(self, server: viser.ViserServer, hand_id: str, model: HandModel, x_offset: float,
                 options: HandOptions | None = None) -> None:
        self.server = server
        self.hand_id = hand_id
        self.model = model
        self.poser = HandPoser(model, VIEW_BUDGET, options)  # the options read the hand's visual stand-ins again
        view = choose_view(model, self.poser)
        # Hand frame -> world: the render camera's right, towards-camera and up become +x, -y and +z, so the
        # palm faces a camera on the -y side and the fingers point up.
        self.to_world = np.stack([view.right, -view.back, view.up])
        open_world = [v for v in self.poser.world(model.open_q) if v is not None]
        points = np.concatenate(open_world) @ self.to_world.T if open_world else np.zeros((1, 3))
        self.lo, self.hi = points.min(axis=0), points.max(axis=0)
        self.width = float(max(self.hi[0] - self.lo[0], self.hi[1] - self.lo[1], 0.05))
        # Stand the hand on z = 0, centred on its slot.
        self.origin = np.array([x_offset - 0.5 * (self.lo[0] + self.hi[0]), -0.5 * (self.lo[1] + self.hi[1]),
                                -self.lo[2]])
        self.height = float(self.hi[2] - self.lo[2])
        self.root = server.scene.add_frame(f"/hands/{hand_id}", show_axes=False, wxyz=_wxyz(self.to_world),
                                           position=tuple(self.origin))
        tips = {i for f in model.fingers for i in f.geometries}
        self.handles: list[Any] = []
        for i, mesh in enumerate(self.poser.meshes):
            if mesh is None:
                self.handles.append(None)
                continue
            self.handles.append(server.scene.add_mesh_simple(
                f"/hands/{hand_id}/geometry_{i}", mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32),
                color=TIP_RGB if i in tips else BODY_RGB, side="double",  # real meshes have unreliable winding
            ))
        self.label = server.scene.add_label(f"/labels/{hand_id}", hand_id, anchor="bottom-center",
                                            position=(x_offset, 0.0, self.height + 0.02))
        self._actuated = {n: i for i, n in enumerate(model.actuated)}
        self._names: tuple[str, ...] = ()
        self._slots: list[tuple[int, int]] = []
        self._last: np.ndarray | None = None
        self.visible = True
        self.pose(model.open_q)

    @property
    def centre(self) -> np.ndarray:
        return np.array([self.origin[0] + 0.5 * (self.lo[0] + self.hi[0]), 0.0, 0.5 * self.height])

    def full_from_state(self, state: HandState) -> np.ndarray:
        """Positions of every non-fixed joint: measured where the HAL reports them, else from the couplings."""
        if tuple(state.names) != self._names:
            index = {j.name: i for i, j in enumerate(self.model.joints)}
            self._names = tuple(state.names)
            self._slots = [(k, index[n]) for k, n in enumerate(state.names) if n in index]
        q_act = self.model.open_q.copy()
        for k, n in enumerate(state.names):
            if n in self._actuated:
                q_act[self._actuated[n]] = state.position[k]
        full = self.model.full_positions(q_act)
        for k, i in self._slots:
            full[i] = state.position[k]
        return full

    def pose(self, q_act: np.ndarray | None = None, full: np.ndarray | None = None) -> bool:
        """Move the meshes; False (and nothing sent) when the hand has not moved visibly."""
        if full is None:
            assert q_act is not None, "pose() needs q_act or full"
            full = self.model.full_positions(q_act)
        if self._last is not None and np.allclose(full, self._last, atol=1e-4):
            return False
        self._last = full.copy()
        with self.server.atomic():  # one websocket batch per frame
            for handle, (rotation, translation) in zip(self.handles, self.poser.place(full), strict=True):
                if handle is not None:
                    handle.position = tuple(float(v) for v in translation)
                    handle.wxyz = _wxyz(rotation)
        return True

    def set_visible(self, visible: bool) -> None:
        if visible != self.visible:  # every property write is a websocket message
            self.visible = visible
            self.root.visible = visible
            self.label.visible = visible


# ============================================================================================= panels


@dataclass
class HandPanel:
    """The GUI of one alive hand: status, closure, one button per action, goal progress and result."""

    hand_id: str
    folder: Any
    status: Any
    closure: Any
    progress: Any
    result: Any
    actions_folder: Any | None = None
    buttons: list[Any] = field(default_factory=list)
    catalog: ActionCatalog | None = None

    def remove(self) -> None:
        self.folder.remove()


@dataclass
class HandLive:
    """What the bus says about one hand."""

    alive: bool = False
    info: HandInfo | None = None
    catalog: ActionCatalog | None = None
    state: HandState | None = None
    state_count: int = 0


class Viewer:
    """The web page: hands from `sources` drawn in 3D, every alive hand listed and commandable."""

    def __init__(self, session: zenoh.Session, sources: Sequence[HandSource], host: str = "127.0.0.1",
                 port: int = 8080, space: bus.KeySpace | None = None, options: HandOptions | None = None) -> None:
        import viser

        self.session = session
        self.space = space or bus.KeySpace.from_env()
        self.server = viser.ViserServer(host=host, port=port, label="zee", verbose=False)
        self.server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
        self.server.gui.main_panel.dock_right()
        self.server.scene.set_up_direction("+z")
        self.server.scene.world_axes.visible = False
        self._lock = threading.Lock()
        self.live: dict[str, HandLive] = {}
        self.scenes: dict[str, HandScene] = {}
        self.panels: dict[str, HandPanel] = {}
        self.clients: dict[str, HandClient] = {}
        self._build_scenes(sources, options or HandOptions())
        self.intro = self.server.gui.add_markdown(self._intro_text(), order=0)
        self._declared: list[Any] = [
            bus.declare_latched_messages(session, self.space, MODEL, HandInfo, self._on_description),
            bus.declare_latched_messages(session, self.space, CATALOG, ActionCatalog, self._on_description),
            bus.TypedSubscriber(session, self.space.all_hands(STATE), HandState, self._on_state),
        ]
        self.presence = bus.PresenceWatcher(session, self.space, "hal", self._on_presence)
        self._stop = threading.Event()
        self._worker = threading.Thread(target=self._run, name="zee-viewer", daemon=True)
        self._worker.start()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}/"

    # -------------------------------------------------------------------------------------------- setup

    def _build_scenes(self, sources: Sequence[HandSource], options: HandOptions) -> None:
        x = 0.0
        for source in sources:
            hand_id, model = source.load(options)
            scene = HandScene(self.server, hand_id, model, x, options)
            scene.set_visible(False)  # until its HAL is alive
            # The next hand stands one hand width further, plus a gap.
            x += 0.5 * scene.width + 0.5 * max(scene.width, 0.08) + 0.06
            self.scenes[hand_id] = scene
        if self.scenes:
            first = next(iter(self.scenes.values()))
            last = list(self.scenes.values())[-1]
            centre = 0.5 * (first.centre + last.centre)
            span = max(last.centre[0] - first.centre[0] + first.width, max(s.height for s in self.scenes.values()))
            self.server.initial_camera.look_at = tuple(centre)
            # viser's 75° field of view holds `span` from 0.65 span away; a little further leaves a margin.
            self.server.initial_camera.position = (float(centre[0]), float(-0.9 * span), float(centre[2] + 0.35 * span))
            self.server.initial_camera.up = (0.0, 0.0, 1.0)
            self.server.scene.add_grid("/floor", width=2 * span + 0.1, height=2 * span + 0.1, plane="xy",
                                       cell_size=0.01, section_size=0.05, position=(float(centre[0]), 0.0, 0.0))

    def _intro_text(self) -> str:
        with self._lock:
            alive = sorted(h for h, live in self.live.items() if live.alive)
        drawn = ", ".join(self.scenes) or "none (pass --hand ID=URDF,SRDF)"
        return (f"**zee** · hands alive: {', '.join(alive) if alive else 'none yet'}  \n"
                f"drawn in 3D: {drawn}")

    # ---------------------------------------------------------------------------------- bus callbacks
    # These run on Zenoh threads: they only record what arrived; the worker thread updates the page.

    def _hand(self, hand: str) -> HandLive:
        with self._lock:
            return self.live.setdefault(hand, HandLive())

    def _on_presence(self, hand: str, alive: bool) -> None:
        self._hand(hand).alive = alive

    def _on_description(self, hand: str, message: HandInfo | ActionCatalog, _source: str | None = None) -> None:
        live = self._hand(hand)
        if isinstance(message, HandInfo):
            live.info = message
        else:
            live.catalog = message

    def _on_state(self, state: HandState, sample: zenoh.Sample) -> None:
        parts = self.space.split(str(sample.key_expr))
        if parts is not None:
            live = self._hand(parts[0])
            live.state = state
            live.state_count += 1

    # ------------------------------------------------------------------------------------ page updates

    def _run(self) -> None:
        next_status = 0.0
        while not self._stop.wait(1.0 / FRAME_HZ):
            try:
                now = time.monotonic()
                self._sync_panels()
                self._sync_poses()
                if now >= next_status:
                    next_status = now + 1.0 / STATUS_HZ
                    self._sync_status()
            except Exception:  # the page must keep running whatever one update did
                log.exception("viewer update failed")

    def _sync_panels(self) -> None:
        with self._lock:
            snapshot = {h: (live.alive, live.catalog) for h, live in self.live.items()}
        changed = False
        for hand, (alive, catalog) in sorted(snapshot.items()):
            panel = self.panels.get(hand)
            if alive and panel is None:
                panel = self.panels[hand] = self._build_panel(hand)
                changed = True
            elif not alive and panel is not None:
                panel.remove()
                del self.panels[hand]
                changed = True
                panel = None
            if panel is not None and catalog is not None and catalog is not panel.catalog:
                self._build_actions(panel, catalog)
            if hand in self.scenes:
                self.scenes[hand].set_visible(alive)
        if changed:
            self.intro.content = self._intro_text()

    def _sync_poses(self) -> None:
        for hand, scene in self.scenes.items():
            with self._lock:
                live = self.live.get(hand)
                state = live.state if live is not None and live.alive else None
            if state is not None and state.names:
                scene.pose(full=scene.full_from_state(state))

    def _sync_status(self) -> None:
        for hand, panel in list(self.panels.items()):
            with self._lock:
                live = self.live.get(hand, HandLive())
                info, catalog, state, count = live.info, live.catalog, live.state, live.state_count
            lines = [f"**{hand}** · HAL alive · {count} states received"]
            if info is not None:
                lines.append(f"robot {info.robot} · {len(info.actuated)} actuated joints · {len(info.fingers)} fingers")
            if info is None or catalog is None:
                lines.append("no model or catalog yet: is the extractor serving this hand?")
            if hand in self.scenes:
                if info is not None and info.urdf_sha256 != self.scenes[hand].model.urdf_sha256:
                    lines.append("⚠ the URDF given to the viewer is not the one the extractor serves")
            else:
                lines.append("not drawn: start the viewer with --hand ID=URDF,SRDF to see it in 3D")
            if state is not None and state.faults:
                lines.append("faults: " + ", ".join(f.code for f in state.faults))
            if state is not None and state.stalled:
                lines.append("stalled: " + ", ".join(state.stalled))
            text = "  \n".join(lines)
            if panel.status.content != text:
                panel.status.content = text

    def _build_panel(self, hand: str) -> HandPanel:
        gui = self.server.gui
        folder = gui.add_folder(f"hand {hand}", order=10 + len(self.panels))
        with folder:
            status = gui.add_markdown(f"**{hand}** · HAL alive")
            closure = gui.add_slider("closure %", min=0, max=100, step=1, initial_value=100,
                                     hint="How far to close: 0 is the open pose, 100 the action's pose")
            progress = gui.add_progress_bar(0.0, animated=False)
            result = gui.add_markdown("no goal yet")
            cancel = gui.add_button("cancel goal", color="gray", hint="Stop the running goal where the hand is")
        panel = HandPanel(hand, folder, status, closure, progress, result)
        cancel.on_click(lambda _event: self._spawn(self._cancel, panel))
        return panel

    def _build_actions(self, panel: HandPanel, catalog: ActionCatalog) -> None:
        if panel.actions_folder is not None:
            panel.actions_folder.remove()
        panel.catalog = catalog
        gui = self.server.gui
        with panel.folder:
            # One hand's list starts open, so that a second hand's panel stays in reach below it: the first hand
            # drawn in 3D (the one the user looks at), else the first hand. Panels come in liveliness order,
            # which is not the order the HALs were started in.
            drawn = [p for hand, p in self.panels.items() if hand in self.scenes] or list(self.panels.values())
            opened = panel is next(iter(drawn), panel)
            panel.actions_folder = gui.add_folder(f"actions ({len(catalog.actions)})", expand_by_default=opened)
            with panel.actions_folder:
                panel.buttons = []
                for action in catalog.actions:
                    targets = ", ".join(f"{j} → {v:.3f}" for j, v in action.targets.items())
                    button = gui.add_button(action_label(action), hint=f"{kind_of(action)}: {targets}")
                    button.on_click(self._grasp_on_click(panel, action))
                    panel.buttons.append(button)

    # ------------------------------------------------------------------------------------------ goals

    def _grasp_on_click(self, panel: HandPanel, action: AnyAction) -> Callable[[Any], None]:
        return lambda _event: self._spawn(self._grasp, panel, action)

    def _spawn(self, target: Any, *args: Any) -> None:
        # Goals block for seconds; viser's callback pool must stay free for other clicks.
        threading.Thread(target=target, args=args, daemon=True).start()

    def client(self, hand: str) -> HandClient:
        from zee.client import HandClient

        with self._lock:
            if hand not in self.clients:
                self.clients[hand] = HandClient(self.session, hand, self.space)
            return self.clients[hand]

    def _grasp(self, panel: HandPanel, action: AnyAction) -> None:
        closure = float(panel.closure.value)
        what = f"{action_label(action)} to {closure:.0f} %"
        panel.progress.value = 0.0
        panel.result.content = f"sending {what} …"
        start = time.monotonic()

        def on_feedback(feedback: GoalFeedback) -> None:
            panel.progress.value = float(feedback.progress)

        log.info("%s: sending %s", panel.hand_id, what)
        try:
            client = self.client(panel.hand_id)
            goal_id = client.send(GraspGoal(action.name, list(action.elements), closure=closure), on_feedback)
            panel.result.content = f"running {what} (goal {goal_id})"
            result = client.wait(goal_id, GOAL_TIMEOUT_S)
        except bus.RpcError as exc:
            log.info("%s: %s rejected: %s", panel.hand_id, what, exc)
            panel.result.content = f"**rejected**: {exc}"
            return
        except Exception:  # a thread of its own: say what broke instead of dying unseen
            log.exception("%s: %s failed", panel.hand_id, what)
            panel.result.content = f"**failed** to send {what}; see the viewer's log"
            return
        log.info("%s: %s ended %s", panel.hand_id, what, result.status.value if result else "without a result")
        if result is None:
            panel.result.content = f"**no result** for {what} within {GOAL_TIMEOUT_S:.0f} s"
            return
        if result.status in OK_STATUSES:
            panel.progress.value = 100.0
        reason = f" ({result.reason})" if result.reason else ""
        panel.result.content = f"**{result.status.value}**{reason} · {what} · {time.monotonic() - start:.2f} s"

    def _cancel(self, panel: HandPanel) -> None:
        try:
            result = self.client(panel.hand_id).cancel()
            panel.result.content = f"**{result.status.value}** (cancel)"
        except bus.RpcError as exc:
            panel.result.content = f"cancel: {exc}"

    # ------------------------------------------------------------------------------------------ close

    def close(self) -> None:
        self._stop.set()
        self._worker.join(5)
        self.presence.close()
        for item in self._declared:
            (item.close if hasattr(item, "close") else item.undeclare)()
        for client in self.clients.values():
            client.close()
        self.server.stop()


# ================================================================================================ CLI


def cmd_view(args: argparse.Namespace) -> int:
    from zee.catalog.source import HandSource

    sources = [HandSource.parse(text) for text in args.hand]
    if len({s.hand for s in sources}) != len(sources):
        raise ZeeError("each --hand needs its own id")
    # Signals are caught before the slow start (web server, models): a Ctrl-C then stops right after it.
    with bus.stop_on_signals() as stop, open_session_from_args(args) as session:
        viewer = Viewer(session, sources, args.host, args.http_port, bus.KeySpace.from_env(),
                        HandOptions.from_args(args))
        try:
            if not stop.is_set():
                print(f"zee view: open {viewer.url} (Ctrl-C stops)", file=sys.stderr, flush=True)
                bus.run_until_signal(stop)
        finally:
            viewer.close()
    return 0


def add_commands(subparsers: Any) -> None:
    """Add `zee view` to the CLI's subparsers."""
    p = subparsers.add_parser(
        "view", help="web page showing the live hands in 3D, with their actions to command",
        description="Serve a web page (viser, on localhost) that shows every hand alive on the Zenoh key space "
        "at its live state, lists its catalog and commands any action with a closure slider and a button, "
        "showing the goal's progress and result. Hands are drawn in 3D when their URDF is given with --hand.",
    )
    p.add_argument("--hand", action="append", default=[], metavar="ID=URDF,SRDF",
                   help="a hand to draw: its id on the key space and its files, or a bundled hand's name "
                   "(repeatable)")
    p.add_argument("--host", default="127.0.0.1", help="address the page is served on (default 127.0.0.1)")
    p.add_argument("--http-port", type=int, default=8080, help="port of the page (default 8080)")
    HandOptions.add_arguments(p)
    add_session_arguments(p)
    p.set_defaults(run=cmd_view)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="zee")
    add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["view", *(sys.argv[1:] if argv is None else argv)])
    logging.basicConfig(level=logging.INFO, format="%(asctime)s viewer %(levelname)s %(message)s")
    return run_command(lambda: args.run(args), "zee view")


if __name__ == "__main__":
    sys.exit(main())
