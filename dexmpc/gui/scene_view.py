"""The plant's geoms in a viser scene, drawn as a few batched meshes.

Every visible geom is an instance of one unit shape (box, sphere, cylinder; a capsule is a cylinder
and two spheres; a mesh geom is an instance of its own mesh), scaled to its size. A live update sends
each batch's instance poses as one message, and only for the batches that moved: a frame costs a
handful of messages however many bodies the hand has, which keeps the GUI's thread off the GIL the
real-time planner needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

PLANE_SIZE = 0.3  # m: a plane geom (the floor) drawn as a square this wide
PLANE_THICKNESS = 0.001  # m
MOVED_M = 1e-5  # a batch whose instances moved less than this (m, or quaternion units) is not re-sent


def _unit_shapes() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    import trimesh  # viser's own dependency

    shapes = {
        "box": trimesh.creation.box(extents=(1.0, 1.0, 1.0)),
        "sphere": trimesh.creation.icosphere(subdivisions=2, radius=1.0),
        "cylinder": trimesh.creation.cylinder(radius=1.0, height=1.0, sections=20),
    }
    return {k: (np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32)) for k, m in shapes.items()}


@dataclass
class _Batch:
    """Instances of one shape: the geom each follows, its offset along the geom's z axis, its scale."""

    vertices: np.ndarray
    faces: np.ndarray
    geoms: list[int] = field(default_factory=list)
    offsets: list[float] = field(default_factory=list)
    scales: list[tuple[float, float, float]] = field(default_factory=list)
    colors: list[tuple[int, int, int]] = field(default_factory=list)

    def add(self, geom: int, scale: tuple, color: tuple[int, int, int], offset: float = 0.0) -> None:
        self.geoms.append(geom)
        self.offsets.append(offset)
        self.scales.append(scale)
        self.colors.append(color)


def _rgb(rgba: np.ndarray) -> tuple[int, int, int]:
    return tuple(round(255 * float(c)) for c in rgba[:3])  # type: ignore[return-value]


def _batches(model: mujoco.MjModel) -> dict[str, _Batch]:
    units = _unit_shapes()
    batches = {name: _Batch(*shape) for name, shape in units.items()}
    g = mujoco.mjtGeom
    for i in range(model.ngeom):
        if model.geom_rgba[i, 3] == 0:
            continue
        kind, size, color = int(model.geom_type[i]), model.geom_size[i], _rgb(model.geom_rgba[i])
        if kind == g.mjGEOM_PLANE:
            w = [s if s > 0 else PLANE_SIZE for s in size[:2]]
            batches["box"].add(i, (2 * w[0], 2 * w[1], PLANE_THICKNESS), color)
        elif kind == g.mjGEOM_BOX:
            batches["box"].add(i, tuple(2 * size), color)
        elif kind == g.mjGEOM_SPHERE:
            batches["sphere"].add(i, (size[0],) * 3, color)
        elif kind == g.mjGEOM_ELLIPSOID:
            batches["sphere"].add(i, tuple(size), color)
        elif kind == g.mjGEOM_CYLINDER:
            batches["cylinder"].add(i, (size[0], size[0], 2 * size[1]), color)
        elif kind == g.mjGEOM_CAPSULE:
            batches["cylinder"].add(i, (size[0], size[0], 2 * size[1]), color)
            for end in (-1.0, 1.0):
                batches["sphere"].add(i, (size[0],) * 3, color, offset=end * size[1])
        elif kind == g.mjGEOM_MESH:
            mesh = int(model.geom_dataid[i])
            key = f"mesh{mesh}"
            if key not in batches:
                v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
                f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
                batches[key] = _Batch(
                    model.mesh_vert[v0 : v0 + nv].astype(np.float32), model.mesh_face[f0 : f0 + nf].astype(np.uint32)
                )
            batches[key].add(i, (1.0, 1.0, 1.0), color)
    return {name: batch for name, batch in batches.items() if batch.geoms}


def geom_poses(data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """Each geom's world position (ngeom, 3) and rotation matrix (ngeom, 9), copied."""
    return data.geom_xpos.copy(), data.geom_xmat.copy()


def quaternions(xmat: np.ndarray) -> np.ndarray:
    """(N, 9) row-major rotation matrices -> (N, 4) unit quaternions (w, x, y, z)."""
    out = np.empty((len(xmat), 4))
    for row, mat in zip(out, xmat, strict=True):
        mujoco.mju_mat2Quat(row, mat)
    return out


class SceneView:
    """A model's visible geoms in a viser `scene` under `prefix`; `update` moves them to a pose."""

    def __init__(self, scene: object, model: mujoco.MjModel, prefix: str = "/plant") -> None:
        self.model = model
        self._batches = _batches(model)
        self._handles: dict[str, object] = {}
        self._sent: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        for name, batch in self._batches.items():
            positions, wxyzs = self._instances(batch, *geom_poses(data))
            self._handles[name] = scene.add_batched_meshes_simple(
                f"{prefix}/{name}",
                batch.vertices,
                batch.faces,
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_scales=np.asarray(batch.scales, dtype=np.float32),
                batched_colors=np.asarray(batch.colors, dtype=np.uint8),
                lod="off",
            )
            self._sent[name] = (positions, wxyzs)
        self.messages = 0  # batch updates sent so far

    @staticmethod
    def _instances(batch: _Batch, xpos: np.ndarray, xmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        geoms = np.asarray(batch.geoms)
        mats = xmat[geoms]
        positions = xpos[geoms] + mats[:, 2::3] * np.asarray(batch.offsets)[:, None]  # along the geom's z axis
        return positions.astype(np.float32), quaternions(mats).astype(np.float32)

    def update(self, xpos: np.ndarray, xmat: np.ndarray) -> int:
        """Move the geoms to world poses `xpos` (ngeom, 3), `xmat` (ngeom, 9); returns the batches sent."""
        sent = 0
        for name, batch in self._batches.items():
            positions, wxyzs = self._instances(batch, xpos, xmat)
            old_positions, old_wxyzs = self._sent[name]
            moved = max(np.abs(positions - old_positions).max(), np.abs(wxyzs - old_wxyzs).max())
            if moved < MOVED_M:
                continue
            handle = self._handles[name]
            handle.batched_positions, handle.batched_wxyzs = positions, wxyzs
            self._sent[name] = (positions, wxyzs)
            sent += 1
        self.messages += sent
        return sent

    def remove(self) -> None:
        for handle in self._handles.values():
            handle.remove()
        self._handles.clear()
