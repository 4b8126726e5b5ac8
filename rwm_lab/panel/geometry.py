"""MuJoCo geoms -> viser scene nodes: one frame per body, posed from `xpos` / `xquat`.

`geom_specs(model)` turns a compiled model into plain `GeomSpec`s (pure, no viser), and
`BodyNodes` adds them to a viser scene: planes as grids, boxes, spheres, ellipsoids
(scaled icospheres), cylinders, capsules and meshes (triangle meshes). Geoms hang under
their body's frame with their local pose, so a frame update per body moves everything;
world-body geoms are static. All nodes sit under one root frame whose translation the
panel uses to keep the agent in view ("camera follows the agent").
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

GEOM_KINDS = {
    mujoco.mjtGeom.mjGEOM_PLANE: "plane",
    mujoco.mjtGeom.mjGEOM_SPHERE: "sphere",
    mujoco.mjtGeom.mjGEOM_CAPSULE: "capsule",
    mujoco.mjtGeom.mjGEOM_ELLIPSOID: "ellipsoid",
    mujoco.mjtGeom.mjGEOM_CYLINDER: "cylinder",
    mujoco.mjtGeom.mjGEOM_BOX: "box",
    mujoco.mjtGeom.mjGEOM_MESH: "mesh",
}
"""Geom types drawn; others (heightfields, SDFs) are skipped."""

VISIBLE_GROUPS = (0, 1, 2)
"""MuJoCo's default viewer shows geom groups 0-2; group 3+ usually holds collision-only geoms."""

_DEFAULT_RGBA = np.array([0.5, 0.5, 0.5, 1.0], np.float32)


@dataclass(frozen=True)
class GeomSpec:
    geom_id: int
    body_id: int
    kind: str
    """One of GEOM_KINDS' values."""
    size: np.ndarray
    """(3,) MuJoCo geom_size (half-sizes / radius, half-length)."""
    rgba: np.ndarray
    """(4,) colour in [0, 1]."""
    pos: np.ndarray
    """(3,) position in the body frame."""
    quat: np.ndarray
    """(4,) wxyz orientation in the body frame."""
    vertices: np.ndarray | None = None
    """(V, 3) float32 mesh vertices in the geom frame (capsule, mesh)."""
    faces: np.ndarray | None = None
    """(F, 3) uint32 triangle indices (capsule, mesh)."""


def geom_rgba(model: mujoco.MjModel, g: int) -> np.ndarray:
    """(4,) colour of geom g: its material's unless the geom's own rgba was set."""
    rgba = np.asarray(model.geom_rgba[g], np.float32)
    mat = int(model.geom_matid[g])
    if mat >= 0 and np.allclose(rgba, _DEFAULT_RGBA):
        return np.asarray(model.mat_rgba[mat], np.float32)
    return rgba


def capsule_mesh(
    radius: float, half_length: float, segments: int = 16, rings: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """A capsule along z: (V, 3) float32 vertices, (F, 3) uint32 faces (outward winding)."""
    # Latitudes from the south pole to the north pole; each hemisphere gets `rings` bands and
    # the two equator rings (shifted by -/+ half_length) are joined by the cylinder band.
    south = np.linspace(-np.pi / 2, 0.0, rings + 1)
    north = np.linspace(0.0, np.pi / 2, rings + 1)
    lats = np.concatenate([south, north])
    offsets = np.concatenate([np.full(rings + 1, -half_length), np.full(rings + 1, half_length)])
    lon = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    cl, sl = np.cos(lats)[:, None], np.sin(lats)[:, None]
    x = radius * cl * np.cos(lon)[None, :]
    y = radius * cl * np.sin(lon)[None, :]
    z = radius * sl + offsets[:, None] + 0 * lon[None, :]
    verts = np.stack([x, y, z], axis=-1).reshape(-1, 3)
    n_rows = len(lats)
    faces = []
    for r in range(n_rows - 1):
        for s in range(segments):
            a = r * segments + s
            b = r * segments + (s + 1) % segments
            c, d = a + segments, b + segments
            faces += [(a, b, d), (a, d, c)]
    return verts.astype(np.float32), np.asarray(faces, np.uint32)


def mesh_arrays(model: mujoco.MjModel, mesh_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Mesh `mesh_id`'s (V, 3) float32 vertices and (F, 3) uint32 faces, in the geom frame."""
    v0, nv = int(model.mesh_vertadr[mesh_id]), int(model.mesh_vertnum[mesh_id])
    f0, nf = int(model.mesh_faceadr[mesh_id]), int(model.mesh_facenum[mesh_id])
    verts = np.asarray(model.mesh_vert[v0 : v0 + nv], np.float32)
    faces = np.asarray(model.mesh_face[f0 : f0 + nf], np.uint32)
    return verts, faces


def geom_specs(model: mujoco.MjModel, groups: tuple[int, ...] = VISIBLE_GROUPS) -> list[GeomSpec]:
    """Every drawable, visible geom of `model` (alpha > 0, group in `groups`)."""
    specs = []
    for g in range(model.ngeom):
        kind = GEOM_KINDS.get(mujoco.mjtGeom(int(model.geom_type[g])))
        rgba = geom_rgba(model, g)
        if kind is None or rgba[3] <= 0 or int(model.geom_group[g]) not in groups:
            continue
        size = np.asarray(model.geom_size[g], np.float64).copy()
        verts = faces = None
        if kind == "capsule":
            verts, faces = capsule_mesh(size[0], size[1])
        elif kind == "mesh":
            verts, faces = mesh_arrays(model, int(model.geom_dataid[g]))
        specs.append(
            GeomSpec(
                g,
                int(model.geom_bodyid[g]),
                kind,
                size,
                rgba,
                np.asarray(model.geom_pos[g], np.float64).copy(),
                np.asarray(model.geom_quat[g], np.float64).copy(),
                verts,
                faces,
            )
        )
    return specs


def rgb255(rgba: np.ndarray) -> tuple[int, int, int]:
    """(4,) colour in [0, 1] -> an RGB tuple of ints in [0, 255]."""
    return tuple(round(float(c) * 255) for c in np.clip(rgba[:3], 0.0, 1.0))


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (3,) v by the wxyz unit quaternion (4,) q."""
    w, u = q[0], np.asarray(q[1:])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions: the rotation b, then a."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def compose(body_pos, body_quat, local_pos, local_quat) -> tuple[np.ndarray, np.ndarray]:
    """World pose of a child given its parent's pose: ((3,), (4,) wxyz)."""
    return body_pos + quat_rotate(body_quat, local_pos), quat_mul(body_quat, local_quat)


def add_geom(scene, name: str, spec: GeomSpec):
    """Add one geom as a viser node `name` (posed in its parent frame); returns its handle."""
    color = rgb255(spec.rgba)
    opacity = float(spec.rgba[3]) if spec.rgba[3] < 1.0 else None
    pose = {"position": spec.pos, "wxyz": spec.quat}
    s = spec.size
    if spec.kind == "plane":
        infinite = s[0] <= 0 or s[1] <= 0
        cell = float(s[2]) if s[2] > 0 else 0.1
        return scene.add_grid(
            name,
            width=2 * float(s[0]) or 10.0,
            height=2 * float(s[1]) or 10.0,
            plane="xy",
            cell_size=cell,
            section_size=5 * cell,
            cell_color=tuple(int(c * 0.8) for c in color),
            section_color=tuple(int(c * 0.6) for c in color),
            plane_color=color,
            plane_opacity=0.9,
            infinite_grid=infinite,
            shadow_opacity=0.2,
            **pose,
        )
    if spec.kind == "sphere":
        return scene.add_icosphere(
            name, radius=float(s[0]), color=color, opacity=opacity, subdivisions=2, **pose
        )
    if spec.kind == "ellipsoid":
        return scene.add_icosphere(
            name,
            radius=1.0,
            color=color,
            opacity=opacity,
            subdivisions=2,
            scale=tuple(float(x) for x in s),
            **pose,
        )
    if spec.kind == "box":
        return scene.add_box(name, color=color, dimensions=2 * s, opacity=opacity, **pose)
    if spec.kind == "cylinder":  # both MuJoCo's and viser's cylinders run along local z
        return scene.add_cylinder(
            name, radius=float(s[0]), height=2 * float(s[1]), color=color, opacity=opacity, **pose
        )
    if spec.kind in ("capsule", "mesh"):
        return scene.add_mesh_simple(
            name,
            spec.vertices,
            spec.faces,
            color=color,
            opacity=opacity,
            flat_shading=spec.kind == "mesh",
            **pose,
        )
    raise ValueError(f"geom kind {spec.kind!r}; accepted: {', '.join(GEOM_KINDS.values())}")


class BodyNodes:
    """The viser nodes of one MuJoCo model: a root frame, a frame per moving body, its geoms."""

    def __init__(
        self,
        scene,
        model: mujoco.MjModel,
        root: str = "/mujoco",
        specs: list[GeomSpec] | None = None,
    ):
        self.scene = scene
        self.root_name = root
        self.root = scene.add_frame(root, show_axes=False)
        specs = geom_specs(model) if specs is None else specs
        self.body_ids = sorted({s.body_id for s in specs if s.body_id != 0})
        self.frames = {}
        self.geoms = {}
        try:
            for b in self.body_ids:
                self.frames[b] = scene.add_frame(f"{root}/{_body_node(model, b)}", show_axes=False)
            for s in specs:
                parent = f"{root}/{_body_node(model, s.body_id)}" if s.body_id else f"{root}/world"
                self.geoms[s.geom_id] = add_geom(scene, f"{parent}/geom{s.geom_id}", s)
        except Exception:
            self.root.remove()  # no half-built model left in the scene
            raise

    def update(self, data: mujoco.MjData) -> None:
        """Pose every body frame from `xpos` / `xquat` (call inside `server.atomic()`)."""
        self.pose(data.xpos, data.xquat)

    def pose(self, xpos: np.ndarray, xquat: np.ndarray) -> None:
        """Pose every body frame from (nbody, 3) positions and (nbody, 4) quaternions."""
        for b, frame in self.frames.items():
            frame.position = xpos[b]
            frame.wxyz = xquat[b]

    def set_offset(self, offset: np.ndarray) -> None:
        """Translate the whole model (the panel keeps the agent in view this way)."""
        self.root.position = offset

    def remove(self) -> None:
        self.root.remove()  # removing a frame removes its children


def _body_node(model: mujoco.MjModel, b: int) -> str:
    name = model.body(b).name or f"body{b}"
    safe = "".join(c if c.isalnum() or c in "_-" else "_" for c in name)
    return f"b{b}_{safe}"


def follow_body(model: mujoco.MjModel) -> int:
    """The body the camera follows: `torso` if there is one, else the first moving body."""
    for b in range(1, model.nbody):
        if model.body(b).name == "torso":
            return b
    return 1 if model.nbody > 1 else 0


class PoseBlend:
    """The body poses after the last two agent steps drawn, and the pose between them at a
    simulated time: the page moves at its frame rate while the simulation moves in agent
    steps (50 ms on dm_control: 20 poses a second at 1x for 30 frames a second). Positions are
    blended linearly, quaternions along the shorter arc (normalised)."""

    def __init__(self):
        self._a: tuple[float, np.ndarray, np.ndarray] | None = None
        self._b: tuple[float, np.ndarray, np.ndarray] | None = None
        self.pushes = 0
        """Poses pushed so far (with the blend weight, what identifies a drawn pose)."""

    def push(self, t: float, xpos: np.ndarray, xquat: np.ndarray, snap: bool = False) -> None:
        """The poses at simulated time `t` (copied); `snap`: no blend from the previous ones
        (an episode restarted in between; also when the body or the clock changed)."""
        new = (float(t), np.array(xpos, np.float64), np.array(xquat, np.float64))
        snap = snap or self._b is None or self._b[1].shape != new[1].shape or t < self._b[0]
        self._a = new if snap else self._b
        self._b = new
        self.pushes += 1

    def at(self, t: float | None) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(positions, quaternions, w) at simulated time `t`, w in [0, 1] the share of the
        latest poses; None: the latest (w = 1). None before the first `push`."""
        if self._b is None:
            return None
        t1, p1, q1 = self._b
        t0, p0, q0 = self._a
        if t is None or t >= t1 or t1 <= t0:
            return p1, q1, 1.0
        w = max(0.0, (t - t0) / (t1 - t0))
        q0 = np.where((np.sum(q0 * q1, axis=1) < 0)[:, None], -q0, q0)
        q = q0 + w * (q1 - q0)
        q /= np.maximum(np.linalg.norm(q, axis=1, keepdims=True), 1e-12)
        return p0 + w * (p1 - p0), q, w
