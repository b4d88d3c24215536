"""The plant's geoms in a viser scene, drawn as a few batched meshes.

Every visible geom is an instance of one unit shape (box, sphere, cylinder; a capsule is a cylinder
and two spheres; a mesh geom is an instance of its own mesh), scaled to its size, in a batch of
its shape and colour. A live update sends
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
    """Instances of one shape and colour: the geom each follows, its offset along the geom's z axis,
    its scale."""

    vertices: np.ndarray
    faces: np.ndarray
    color: tuple[int, int, int]
    geoms: list[int] = field(default_factory=list)
    offsets: list[float] = field(default_factory=list)
    scales: list[tuple[float, float, float]] = field(default_factory=list)

    def coloured_mesh(self) -> object:
        """The unit shape as a trimesh in the batch's colour (viser's client takes a batch's colour
        from its mesh's vertex colours)."""
        import trimesh

        rgba = np.array([*self.color, 255], dtype=np.uint8)
        return trimesh.Trimesh(self.vertices, self.faces, vertex_colors=np.tile(rgba, (len(self.vertices), 1)),
                               process=False)  # fmt: skip

    def add(self, geom: int, scale: tuple, offset: float = 0.0) -> None:
        self.geoms.append(geom)
        self.offsets.append(offset)
        self.scales.append(scale)


def _rgb(rgba: np.ndarray) -> tuple[int, int, int]:
    return tuple(round(255 * float(c)) for c in rgba[:3])  # type: ignore[return-value]


def _batches(model: mujoco.MjModel) -> dict[str, _Batch]:
    """The visible geoms grouped by shape and colour (viser's client draws a batch in one colour)."""
    units = _unit_shapes()
    batches: dict[str, _Batch] = {}

    def add(shape: str, geom: int, scale: tuple, color: tuple[int, int, int], offset: float = 0.0) -> None:
        key = f"{shape}_{color[0]}_{color[1]}_{color[2]}"
        if key not in batches:
            if shape in units:
                batches[key] = _Batch(*units[shape], color)
            else:  # a mesh: its own vertices
                mesh = int(model.geom_dataid[geom])
                v0, nv = model.mesh_vertadr[mesh], model.mesh_vertnum[mesh]
                f0, nf = model.mesh_faceadr[mesh], model.mesh_facenum[mesh]
                vertices, faces = model.mesh_vert[v0 : v0 + nv], model.mesh_face[f0 : f0 + nf]
                batches[key] = _Batch(vertices.astype(np.float32), faces.astype(np.uint32), color)
        batches[key].add(geom, scale, offset)

    g = mujoco.mjtGeom
    for i in range(model.ngeom):
        if model.geom_rgba[i, 3] == 0:
            continue
        kind, size, color = int(model.geom_type[i]), model.geom_size[i], _rgb(model.geom_rgba[i])
        if kind == g.mjGEOM_PLANE:
            w = [s if s > 0 else PLANE_SIZE for s in size[:2]]
            add("box", i, (2 * w[0], 2 * w[1], PLANE_THICKNESS), color)
        elif kind == g.mjGEOM_BOX:
            add("box", i, tuple(2 * size), color)
        elif kind == g.mjGEOM_SPHERE:
            add("sphere", i, (size[0],) * 3, color)
        elif kind == g.mjGEOM_ELLIPSOID:
            add("sphere", i, tuple(size), color)
        elif kind in (g.mjGEOM_CYLINDER, g.mjGEOM_CAPSULE):
            add("cylinder", i, (size[0], size[0], 2 * size[1]), color)
            if kind == g.mjGEOM_CAPSULE:
                for end in (-1.0, 1.0):
                    add("sphere", i, (size[0],) * 3, color, offset=end * size[1])
        elif kind == g.mjGEOM_MESH:
            add(f"mesh{int(model.geom_dataid[i])}", i, (1.0, 1.0, 1.0), color)
    return batches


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
            self._handles[name] = scene.add_batched_meshes_trimesh(
                f"{prefix}/{name}",
                batch.coloured_mesh(),
                batched_wxyzs=wxyzs,
                batched_positions=positions,
                batched_scales=np.asarray(batch.scales, dtype=np.float32),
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
