"""Scene files: read, validate (typed errors naming the file and the field), and add to a MuJoCo spec."""

from __future__ import annotations

from pathlib import Path

import coal
import mujoco
import numpy as np

from schemas.sim import Scene, SceneObject, Shape
from zee.catalog.files import read_structured
from zee.errors import HandDescriptionError
from zee.model.hand import HandModel
from zee.model.handinput import HandOptions
from zee.physics.build import CONTACT_SOLREF, WORLD_CONAFFINITY, WORLD_CONTYPE, rpy_quat

TABLE_THICKNESS = 0.04  # m
SIZES = {Shape.BOX: 3, Shape.SPHERE: 1, Shape.CYLINDER: 2, Shape.MESH: 3}
SCENES_DIR = Path(__file__).parent / "scenes"


class SceneError(HandDescriptionError):
    """A scene file is unusable; ``element`` names the field (``objects[1].mass``)."""

    code = "bad_scene"


def scene_path(name: str) -> Path:
    """A scene file path, or the name of a shipped scene (``five_finger_cylinder``)."""
    path = Path(name)
    if path.suffix or path.exists():
        return path
    return SCENES_DIR / f"{name}.yaml"


def shipped_scenes() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.yaml"))


def load_scene(path: Path) -> Scene:
    """Read and check a scene file. Every problem is a :class:`SceneError`; nothing is built."""
    if not path.is_file():
        raise SceneError("scene file not found", path)
    try:
        scene = read_structured(path, Scene)
    except HandDescriptionError as exc:
        problem = exc.problem
        field = None
        if "at `$." in problem:  # msgspec names the path: "... - at `$.objects[0].mass`"
            field = problem.rsplit("at `$.", 1)[1].rstrip("`")
        raise SceneError(problem, path, exc.line, field) from None
    names: set[str] = set()
    for k, obj in enumerate(scene.objects):
        where = f"objects[{k}]"
        if obj.name in names:
            raise SceneError(f"object name '{obj.name}' used twice", path, None, f"{where}.name")
        names.add(obj.name)
        if len(obj.size) != SIZES[obj.shape] and not (obj.shape == Shape.MESH and not obj.size):
            raise SceneError(f"a {obj.shape.value} needs {SIZES[obj.shape]} sizes, got {len(obj.size)}", path,
                             None, f"{where}.size")
        if obj.shape == Shape.MESH:
            if not obj.mesh:
                raise SceneError("a mesh object needs `mesh`: a file", path, None, f"{where}.mesh")
            if not mesh_file(path, obj).is_file():
                raise SceneError(f"mesh file '{obj.mesh}' not found", path, None, f"{where}.mesh")
        elif obj.mesh is not None:
            raise SceneError(f"`mesh` is only for shape mesh, not {obj.shape.value}", path, None, f"{where}.mesh")
    return scene


def hand_in_scene(hand_arg: str, scene_arg: str | None,
                  options: HandOptions | None = None) -> tuple[str, HandModel, Scene, Path | None]:
    """Hand id, model, scene and scene file from the command-line values (`HAND=URDF,SRDF`, a scene file or
    shipped name, or none); typed errors."""
    from zee.catalog.source import HandSource

    hand, model = HandSource.parse(hand_arg).load(options or HandOptions())
    path = scene_path(scene_arg) if scene_arg else None
    scene = load_scene(path) if path else Scene()
    return hand, model, scene, path


def mesh_file(scene_file: Path, obj: SceneObject) -> Path:
    assert obj.mesh is not None
    mesh = Path(obj.mesh)
    return mesh if mesh.is_absolute() else scene_file.parent / mesh


def add_world(spec: mujoco.MjSpec, scene: Scene, scene_file: Path | None) -> None:
    """Floor light, optional table (top at z = 0) and the scene's objects, each a free body."""
    spec.worldbody.add_light(pos=[0, 0, 1.5], dir=[0, 0, -1], diffuse=[0.8, 0.8, 0.8])
    if scene.table is not None:
        top = spec.worldbody.add_geom()
        top.name = "table"
        top.type = mujoco.mjtGeom.mjGEOM_BOX
        top.size = [scene.table.size[0] / 2, scene.table.size[1] / 2, TABLE_THICKNESS / 2]
        top.pos = [0.0, 0.0, -TABLE_THICKNESS / 2]
        top.friction = [scene.table.friction, 0.005, 0.0001]
        top.solref = list(CONTACT_SOLREF)
        top.contype, top.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
        top.rgba = [0.55, 0.42, 0.3, 1.0]
    for obj in scene.objects:
        body = spec.worldbody.add_body()
        body.name = f"obj_{obj.name}"
        body.pos, body.quat = obj.pose.position, rpy_quat(obj.pose.rpy)
        body.add_freejoint()
        geom = body.add_geom()
        geom.name = f"obj_{obj.name}"
        geom.mass = obj.mass
        geom.friction = [obj.friction, 0.005, 0.0001]
        geom.condim = 4
        geom.solref = list(CONTACT_SOLREF)
        geom.contype, geom.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY
        geom.rgba = obj.rgba
        if obj.shape == Shape.BOX:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_BOX, [s / 2 for s in obj.size]
        elif obj.shape == Shape.SPHERE:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_SPHERE, [obj.size[0], 0, 0]
        elif obj.shape == Shape.CYLINDER:
            geom.type, geom.size = mujoco.mjtGeom.mjGEOM_CYLINDER, [obj.size[0], obj.size[1] / 2, 0]
        else:
            assert scene_file is not None
            vertices = _mesh_vertices(mesh_file(scene_file, obj), obj.size or [1.0, 1.0, 1.0])
            mesh = spec.add_mesh()
            mesh.name = f"mesh_obj_{obj.name}"
            mesh.uservert = vertices.ravel().tolist()
            mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
            geom.type, geom.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
            # The inertia of the mesh's bounding box: thin or open meshes have no usable volume of their own.
            low, high = vertices.min(0), vertices.max(0)
            centre, extent = (low + high) / 2, np.maximum(high - low, 1e-3)
            body.explicitinertial, body.mass, body.ipos = True, obj.mass, centre.tolist()
            ex, ey, ez = extent**2
            body.inertia = (obj.mass / 12 * np.array([ey + ez, ex + ez, ex + ey])).tolist()
            geom.mass = 0.0


def _mesh_vertices(path: Path, scale: list[float]) -> np.ndarray:
    """Vertices of any mesh file coal's loader reads (STL, OBJ, DAE, ...), scaled."""
    try:
        shape = coal.MeshLoader().load(str(path), np.asarray(scale, dtype=float))
    except Exception as exc:  # assimp's errors come as several types
        raise SceneError(f"cannot read mesh: {exc}", path) from None
    return np.asarray(shape.vertices(), dtype=float)
