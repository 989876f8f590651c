"""Offscreen pictures of a MuJoCo scene: the snapshot a running hal_mujoco answers, and `zee render --sim`."""

from __future__ import annotations

import io
import logging
from pathlib import Path

import mujoco
import numpy as np

from zee.catalog.source import resolve_hand
from zee.model.hand import HandModel
from zee.physics.scene import load_scene, scene_path
from zee.physics.sim import SimHand

log = logging.getLogger("zee.hal_mujoco")


def render(model: mujoco.MjModel, data: mujoco.MjData, width: int, height: int) -> np.ndarray:
    """RGB image from the scene's overview camera (offscreen GL: EGL by default, MUJOCO_GL=osmesa also works)."""
    with mujoco.Renderer(model, height, width) as renderer:
        renderer.update_scene(data, camera="overview")
        return renderer.render()


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(image).save(out, format="PNG")
    return out.getvalue()


def write_picture(sim: SimHand, output: Path, width: int = 640, height: int = 480) -> int:
    """The scene after 0.5 s of physics (objects settled, hand open) as a PNG; an exit code."""
    sim.step(0.5)
    try:
        output.write_bytes(png_bytes(render(sim.model, sim.data, width, height)))
    except Exception as exc:  # no GL, or an unwritable path
        log.error("cannot render the scene: %s", exc)
        return 1
    log.info("wrote %s", output)
    return 0


def render_scene(urdf: str | None, srdf: str | None, scene_arg: str, output: str | None) -> int:
    """`zee render --sim SCENE`: the hand given (or the scene's own) in the scene, to ``output``."""
    path = scene_path(scene_arg)
    scene = load_scene(path)
    hand_files = resolve_hand(urdf, srdf) if urdf else resolve_hand(scene.hand, None)
    model = HandModel(*hand_files)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    return write_picture(SimHand(model, scene, path), Path(output or f"{path.stem}.png"))
