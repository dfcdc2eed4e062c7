"""A MuJoCo scene drawn in viser from the environment's own ``MjModel`` / ``MjData``.

Every drawable geom becomes one viser node under a frame per body; :meth:`MujocoScene.update`
moves the body frames to the poses in ``MjData`` (only the ones that moved are sent). A geom is
drawable when MuJoCo's viewer shows it by default: visual group 0-2 and a visible colour.
Boxes, spheres, ellipsoids, cylinders, capsules, planes and meshes are supported; other types
(height fields, signed-distance fields) are skipped.

Colours follow MuJoCo's rule: a geom with a material and the default geom colour takes the
material's colour, multiplied by the mean colour of the material's RGB texture if it has one
(viser draws flat colours, so a texture is shown as its average).

:class:`SceneView` is the dashboard's 3D scene: the MuJoCo nodes of the environment on screen, the
end-effector path so far and the decision's chunks as end-effector paths; a path whose points did
not change is not sent again, and one of the same length is updated in place, not rebuilt.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
import trimesh
import viser

from dashboards.episodes import COLORS, DecisionRecord, Episode, Frame, ee_path
from dashboards.redraw import Sent

VISIBLE_GROUPS = 3
"""MuJoCo's viewer shows geom groups 0, 1 and 2 by default."""

PLANE_EXTENT = 2.0
"""Half size, in metres, used for an infinite plane (size 0)."""

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], dtype=np.float32)
_SUPPORTED = {
    mujoco.mjtGeom.mjGEOM_PLANE,
    mujoco.mjtGeom.mjGEOM_SPHERE,
    mujoco.mjtGeom.mjGEOM_CAPSULE,
    mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    mujoco.mjtGeom.mjGEOM_CYLINDER,
    mujoco.mjtGeom.mjGEOM_BOX,
    mujoco.mjtGeom.mjGEOM_MESH,
}


def geom_rgba(model: mujoco.MjModel, geom: int) -> np.ndarray:
    """The colour MuJoCo would draw ``geom`` with (see module docstring), RGBA in [0, 1]."""
    rgba = model.geom_rgba[geom].astype(np.float32)
    material = int(model.geom_matid[geom])
    if material < 0 or not np.allclose(rgba, _DEFAULT_RGBA):
        return rgba
    rgba = model.mat_rgba[material].astype(np.float32).copy()
    texture = int(model.mat_texid[material, int(mujoco.mjtTextureRole.mjTEXROLE_RGB)])
    if texture >= 0:
        rgba[:3] *= texture_mean_rgb(model, texture)
    return rgba


def texture_mean_rgb(model: mujoco.MjModel, texture: int) -> np.ndarray:
    """Mean RGB of a texture in [0, 1]."""
    start = int(model.tex_adr[texture])
    channels = int(model.tex_nchannel[texture])
    size = int(model.tex_height[texture]) * int(model.tex_width[texture]) * channels
    pixels = model.tex_data[start : start + size].reshape(-1, channels)
    return (
        pixels[:, :3].mean(axis=0).astype(np.float32) / 255.0
        if channels >= 3
        else np.repeat(pixels.mean() / 255.0, 3).astype(np.float32)
    )


def drawable_geoms(model: mujoco.MjModel) -> list[int]:
    """Ids of the geoms the scene draws: supported type, visible group, non-transparent colour."""
    return [
        geom
        for geom in range(model.ngeom)
        if model.geom_type[geom] in _SUPPORTED
        and model.geom_group[geom] < VISIBLE_GROUPS
        and geom_rgba(model, geom)[3] > 0
    ]


def _capsule_mesh(radius: float, half_length: float) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.capsule(height=2.0 * half_length, radius=radius, count=[16, 16])
    return np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.uint32)


def _mesh_arrays(model: mujoco.MjModel, mesh: int) -> tuple[np.ndarray, np.ndarray]:
    vert, nvert = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    face, nface = int(model.mesh_faceadr[mesh]), int(model.mesh_facenum[mesh])
    return model.mesh_vert[vert : vert + nvert].astype(np.float32), model.mesh_face[face : face + nface].astype(
        np.uint32
    )


def add_geom(scene: viser.SceneApi, name: str, model: mujoco.MjModel, geom: int) -> viser.SceneNodeHandle:
    """One viser node for ``geom``, posed relative to its body's frame."""
    kind = mujoco.mjtGeom(int(model.geom_type[geom]))
    size = model.geom_size[geom].astype(np.float64)
    rgba = geom_rgba(model, geom)
    color = tuple(int(round(255 * c)) for c in rgba[:3])
    style = dict(
        opacity=None if rgba[3] >= 1 else float(rgba[3]), wxyz=model.geom_quat[geom], position=model.geom_pos[geom]
    )
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return scene.add_box(name, color=color, dimensions=2 * size, **style)
    if kind == mujoco.mjtGeom.mjGEOM_PLANE:
        half = [s if s > 0 else PLANE_EXTENT for s in size[:2]]
        return scene.add_box(name, color=color, dimensions=(2 * half[0], 2 * half[1], 1e-3), **style)
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return scene.add_icosphere(name, radius=float(size[0]), color=color, subdivisions=2, **style)
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return scene.add_icosphere(name, radius=1.0, color=color, subdivisions=2, scale=tuple(size), **style)
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return scene.add_cylinder(
            name, radius=float(size[0]), height=2 * float(size[1]), color=color, radial_segments=24, **style
        )
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        vertices, faces = _capsule_mesh(float(size[0]), float(size[1]))
        return scene.add_mesh_simple(name, vertices, faces, color=color, **style)
    if kind == mujoco.mjtGeom.mjGEOM_MESH:
        vertices, faces = _mesh_arrays(model, int(model.geom_dataid[geom]))
        return scene.add_mesh_simple(name, vertices, faces, color=color, **style)
    raise ValueError(
        f"geom {geom} has type {kind.name}, which the dashboard does not draw; "
        f"expected one of {sorted(t.name for t in _SUPPORTED)}"
    )


@dataclass
class MujocoScene:
    """The viser nodes of one MuJoCo model: ``frames`` per body, ``geoms`` per drawable geom."""

    scene: viser.SceneApi
    root: str
    frames: dict[int, viser.FrameHandle]
    geoms: dict[int, viser.SceneNodeHandle]
    _sent: dict[int, np.ndarray]

    @classmethod
    def build(
        cls, scene: viser.SceneApi, model: mujoco.MjModel, data: mujoco.MjData, root: str = "/mujoco"
    ) -> MujocoScene:
        """Create the nodes for every drawable geom of ``model`` at the poses in ``data``."""
        frames: dict[int, viser.FrameHandle] = {}
        geoms: dict[int, viser.SceneNodeHandle] = {}
        for geom in drawable_geoms(model):
            body = int(model.geom_bodyid[geom])
            if body not in frames:
                frames[body] = scene.add_frame(
                    f"{root}/body{body}", show_axes=False, wxyz=data.xquat[body], position=data.xpos[body]
                )
            geoms[geom] = add_geom(scene, f"{root}/body{body}/geom{geom}", model, geom)
        sent = {body: np.concatenate([data.xpos[body], data.xquat[body]]) for body in frames}
        return cls(scene=scene, root=root, frames=frames, geoms=geoms, _sent=sent)

    def update(self, data: mujoco.MjData, tolerance: float = 1e-6) -> int:
        """Move body frames to the poses in ``data``; returns how many frames were sent."""
        moved = 0
        for body, frame in self.frames.items():
            pose = np.concatenate([data.xpos[body], data.xquat[body]])
            if np.max(np.abs(pose - self._sent[body])) > tolerance:
                frame.position, frame.wxyz = pose[:3], pose[3:]
                self._sent[body] = pose
                moved += 1
        return moved

    def remove(self) -> None:
        for node in [*self.geoms.values(), *self.frames.values()]:
            node.remove()
        self.frames.clear()
        self.geoms.clear()
        self._sent.clear()


CHUNK_NAMES = ("proposal", "refined", "expert")


def path_segments(path: np.ndarray) -> np.ndarray:
    """``(C, 2, 3)`` segments through the ``(T, 3)`` points of ``path``, C the next power of two >= T - 1 (at least
    one): the segments past the path's end are its last point, drawn as nothing, so a growing path keeps its node's
    shape for a while and is updated in place rather than rebuilt."""
    segments = np.stack([path[:-1], path[1:]], axis=1) if len(path) > 1 else np.repeat(path[:1, None], 2, axis=1)
    capacity = 1 << max(0, int(len(segments) - 1).bit_length())
    padding = np.broadcast_to(path[-1], (capacity - len(segments), 2, 3))
    return np.concatenate([segments, padding], axis=0)


@dataclass
class SceneView:
    """The dashboard's 3D scene (module docstring) over ``scene``, sending only what changed (``sent``)."""

    scene: viser.SceneApi
    sent: Sent
    mujoco_scene: MujocoScene | None = None
    _model: mujoco.MjModel | None = None
    nodes: dict[str, viser.SceneNodeHandle] = field(default_factory=dict)

    def draw(self, env, episode: Episode, frame: Frame, record: DecisionRecord | None) -> None:
        """The MuJoCo bodies at ``env``'s poses, the path up to ``frame`` and ``record``'s chunks."""
        if self.mujoco_scene is None or self._model is not env.model:
            if self.mujoco_scene is not None:
                self.mujoco_scene.remove()
            self.mujoco_scene, self._model = MujocoScene.build(self.scene, env.model, env.data), env.model
        else:
            self.mujoco_scene.update(env.data)
        path = np.array([f.ee_pos for f in episode.frames[: frame.step + 1]])
        self._segments("/paths/ee", path_segments(path), COLORS["path"], 0.005)
        for name in CHUNK_NAMES:
            chunk = record.chunks.get(name) if record is not None else None
            if chunk is None:
                self._remove(f"/paths/{name}")
                self._remove(f"/paths/{name}_points")
                continue
            points = ee_path(record.ee_start, chunk, episode.action_scale)
            self._segments(f"/paths/{name}", np.stack([points[:-1], points[1:]], axis=1), COLORS[name], 0.004)
            self._points(f"/paths/{name}_points", points[1:], COLORS[name])

    def _segments(self, name: str, segments: np.ndarray, color: tuple[int, int, int], thickness: float) -> None:
        segments = segments.astype(np.float32)
        if not self.sent.changed(self, name, segments):
            return
        node = self.nodes.get(name)
        if node is not None and node.points.shape == segments.shape:
            node.points = segments
        else:
            self.nodes[name] = self.scene.add_line_segments(name, segments, color, thickness=thickness)

    def _points(self, name: str, points: np.ndarray, color: tuple[int, int, int]) -> None:
        points = points.astype(np.float32)
        if not self.sent.changed(self, name, points):
            return
        node = self.nodes.get(name)
        if node is not None and node.points.shape == points.shape:
            node.points = points
        else:
            self.nodes[name] = self.scene.add_point_cloud(name, points, color, point_size=0.01, point_shape="circle")

    def _remove(self, name: str) -> None:
        node = self.nodes.pop(name, None)
        if node is not None:
            node.remove()
            self.sent.forget(self, name)
