"""Object geometry: surface point clouds with outward normals, procedural or loaded from meshes.

Objects are not physics bodies (as in the reference design): each is a fixed set of surface
points with unit outward normals in the OBJECT frame, whose origin is the centre of the
axis-aligned bounding box. Containers are open at +z (their opening faces up when the object
frame is placed z-up).

Procedural shapes (metres, ranges of FACTS.md "Objects" unless said otherwise):

============  ======================================================  ===========================
kind          explicit constructor                                     ``sample_*(rng)`` ranges
============  ======================================================  ===========================
cuboid        ``make_cuboid(x, y, z)``                                 x, z in [0.04, 0.06], y in [0.15, 0.20]
sphere        ``make_sphere(radius)``                                  radius in [0.02, 0.04]
cylinder      ``make_cylinder(radius, height, axis=1)``                height in [0.15, 0.20]; radius in
                                                                       [0.02, 0.03] (our choice: the cuboid's
                                                                       cross-section, well inside the 0.12 m
                                                                       gripper aperture); axis along y by
                                                                       default (lying, like the cuboid)
box           ``make_box(x, y, z, wall=0.01)``                         outer x in [0.15, 0.20], y in [0.15, 0.30],
                                                                       z in [0.10, 0.20]; vertical walls
basket        ``make_basket(x, y, z, wall=0.006, taper=0.8)``         same outer ranges; walls flare out, the
                                                                       floor's footprint is ``taper`` times the
                                                                       opening's
============  ======================================================  ===========================

The containers are closed, watertight thick-walled trays: outer floor and walls (normals out
of the container), a rim at the top, inner walls whose normals point INTO the cavity and an
inner floor facing up, so a camera looking into the opening sees the inside faces (and the
back-face test keeps them) while a camera outside sees the outer faces.

Scanned objects of paper table 1 come from ``<objects_dir>/<folder>/visual.ply``
(``objects_dir`` defaults to the env var ``SIGLONA_OBJECTS``); see :data:`SCANNED_OBJECTS`.

Examples:
    >>> import numpy as np
    >>> from siglona.envs.objects import make_object, sample_cuboid
    >>> cub = sample_cuboid(np.random.default_rng(0))
    >>> cub.points.shape, cub.longest_axis
    ((1000, 3), 1)
    >>> make_object("basket").is_container
    True
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

__all__ = [
    "ObjectGeometry",
    "OBJECT_KINDS",
    "PAPER_OBJECTS",
    "PAPER_TASKS",
    "SCANNED_OBJECTS",
    "DIM_RANGES",
    "OBJECTS_ENV_VAR",
    "sample_surface",
    "geometry_from_mesh",
    "make_cuboid",
    "make_sphere",
    "make_cylinder",
    "make_box",
    "make_basket",
    "sample_cuboid",
    "sample_sphere",
    "sample_cylinder",
    "sample_box",
    "sample_basket",
    "load_mesh",
    "make_object",
    "object_names",
]

OBJECT_KINDS = ("cuboid", "sphere", "cylinder", "basket", "box", "mesh")
CONTAINER_KINDS = ("basket", "box")

#: The eight objects of paper table 1, in the table's column order.
PAPER_OBJECTS = ("cuboid", "apple", "sugar", "sphere", "conditioner", "shampoo", "basket", "box")
#: Task of each table-1 object: short-axis grasp, long-axis grasp or release into a container.
PAPER_TASKS = {
    "cuboid": "short",
    "apple": "short",
    "sugar": "short",
    "sphere": "long",
    "conditioner": "long",
    "shampoo": "long",
    "basket": "release",
    "box": "release",
}
#: Registry name -> folder of the scanned mesh under ``objects_dir`` (file ``visual.ply``).
SCANNED_OBJECTS = {
    "apple": "plastic_apple",
    "sugar": "sugar_box",
    "conditioner": "conditioner",
    "shampoo": "shampoo",
}
SCAN_FILE = "visual.ply"
OBJECTS_ENV_VAR = "SIGLONA_OBJECTS"

#: Ranges used by the ``sample_*`` functions (metres).
DIM_RANGES = {
    "cuboid": {"x": (0.04, 0.06), "y": (0.15, 0.20), "z": (0.04, 0.06)},
    "sphere": {"radius": (0.02, 0.04)},
    "cylinder": {"radius": (0.02, 0.03), "height": (0.15, 0.20)},
    "box": {"x": (0.15, 0.20), "y": (0.15, 0.30), "z": (0.10, 0.20)},
    "basket": {"x": (0.15, 0.20), "y": (0.15, 0.30), "z": (0.10, 0.20)},
}

DEFAULT_NUM_POINTS = 1000


@dataclass
class ObjectGeometry:
    """Surface samples of one object in its own frame (origin at the bounding-box centre).

    Attributes:
        name: registry or user name.
        kind: one of :data:`OBJECT_KINDS`.
        points: ``(N, 3)`` float32 surface points.
        normals: ``(N, 3)`` float32 unit outward normals (into the cavity on a container's
            inner faces, which are outer faces of its walls).
        extents: ``(3,)`` float32 size of the axis-aligned bounding box.
        longest_axis: index (0, 1, 2) of the largest extent; :attr:`longest_axis_vector` is
            the matching unit vector.
        is_container: True for baskets and boxes (release targets).
        dims: the parameters the shape was built from (empty for meshes but ``scale``/``path``).
        mesh: the centred :class:`trimesh.Trimesh` the points were sampled from (for rendering).
    """

    name: str
    kind: str
    points: np.ndarray
    normals: np.ndarray
    extents: np.ndarray
    longest_axis: int
    is_container: bool
    dims: dict = field(default_factory=dict)
    mesh: trimesh.Trimesh | None = field(default=None, repr=False, compare=False)

    @property
    def longest_axis_vector(self) -> np.ndarray:
        v = np.zeros(3, dtype=np.float32)
        v[self.longest_axis] = 1.0
        return v

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def to_torch(self, device=None, dtype=None):
        """``(points, normals)`` as torch tensors ``(N, 3)`` on ``device`` (float32 by default)."""
        import torch

        dtype = torch.float32 if dtype is None else dtype
        return (
            torch.as_tensor(self.points, dtype=dtype, device=device),
            torch.as_tensor(self.normals, dtype=dtype, device=device),
        )


# ---------------------------------------------------------------------------- sampling
def _as_rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def sample_surface(mesh: trimesh.Trimesh, num_points: int = DEFAULT_NUM_POINTS, seed=0):
    """Area-weighted uniform samples on the triangles of ``mesh`` with their face normals.

    Deterministic for a given ``seed`` (an int or a :class:`numpy.random.Generator`, which is
    advanced). The normal of a sample is the unit normal of its triangle, oriented by the
    triangle's winding (``mesh.face_normals``): outward for a correctly wound mesh (see
    :func:`geometry_from_mesh` for how orientation is fixed).

    Returns ``(points (N, 3) float32, normals (N, 3) float32)``.
    """
    rng = _as_rng(seed)
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    total = area.sum()
    if not np.isfinite(total) or total <= 0.0:
        raise ValueError("mesh has no surface area to sample")
    face = rng.choice(len(area), size=int(num_points), p=area / total)
    r1 = rng.random(int(num_points))
    r2 = rng.random(int(num_points))
    s = np.sqrt(r1)
    a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
    points = (1.0 - s)[:, None] * a + (s * (1.0 - r2))[:, None] * b + (s * r2)[:, None] * c
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points.astype(np.float32), normals.astype(np.float32)


def geometry_from_mesh(
    mesh: trimesh.Trimesh,
    name: str,
    kind: str,
    num_points: int = DEFAULT_NUM_POINTS,
    seed=0,
    dims: dict | None = None,
) -> ObjectGeometry:
    """Centres ``mesh`` at its bounding-box centre, fixes its orientation, samples its surface.

    Orientation: a watertight mesh gets consistent, outward winding from
    :func:`trimesh.repair.fix_normals`. A mesh that is not watertight (e.g. a scan with holes)
    keeps its own triangle winding (the normals it was saved with); only if its winding is
    consistent and its signed volume is negative is the whole mesh inverted.
    """
    mesh = mesh.copy(include_cache=False) if hasattr(mesh, "copy") else mesh
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    if mesh.is_watertight:
        trimesh.repair.fix_normals(mesh, multibody=True)
    elif mesh.is_winding_consistent and mesh.volume < 0:
        mesh.invert()
    points, normals = sample_surface(mesh, num_points, seed)
    extents = np.asarray(mesh.extents, dtype=np.float32)
    return ObjectGeometry(
        name=name,
        kind=kind,
        points=points,
        normals=normals,
        extents=extents,
        longest_axis=int(np.argmax(extents)),
        is_container=kind in CONTAINER_KINDS,
        dims=dict(dims or {}),
        mesh=mesh,
    )


# ---------------------------------------------------------------------------- procedural shapes
def _check_positive(**values):
    for key, v in values.items():
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{key} must be a positive length, got {v!r}")


def make_cuboid(x: float, y: float, z: float, *, num_points=DEFAULT_NUM_POINTS, seed=0, name="cuboid"):
    """Solid cuboid of size ``x * y * z``."""
    _check_positive(x=x, y=y, z=z)
    mesh = trimesh.creation.box(extents=(x, y, z))
    return geometry_from_mesh(mesh, name, "cuboid", num_points, seed, {"x": x, "y": y, "z": z})


def make_sphere(radius: float, *, num_points=DEFAULT_NUM_POINTS, seed=0, name="sphere", subdivisions=3):
    """Sphere (icosphere of ``subdivisions``, 1280 faces by default)."""
    _check_positive(radius=radius)
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return geometry_from_mesh(mesh, name, "sphere", num_points, seed, {"radius": radius})


def make_cylinder(
    radius: float, height: float, *, axis: int = 1, num_points=DEFAULT_NUM_POINTS, seed=0, name="cylinder",
    sections: int = 48,
):
    """Closed cylinder whose axis is object axis ``axis`` (0 x, 1 y: lying, default; 2 z: upright)."""
    _check_positive(radius=radius, height=height)
    if axis not in (0, 1, 2):
        raise ValueError("axis must be 0, 1 or 2")
    mesh = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)  # along z
    if axis != 2:
        target = np.eye(3)[axis]
        mesh.apply_transform(trimesh.geometry.align_vectors([0.0, 0.0, 1.0], target))
    return geometry_from_mesh(
        mesh, name, "cylinder", num_points, seed, {"radius": radius, "height": height, "axis": axis}
    )


def _open_container_mesh(x, y, z, wall, floor, taper):
    """Watertight open-top tray: outer box (bottom footprint scaled by ``taper``) minus a cavity."""
    hx, hy, hz = 0.5 * x, 0.5 * y, 0.5 * z
    if not (0 < wall < min(hx, hy) * taper and 0 < floor < z):
        raise ValueError("wall/floor thickness too large for the container size")
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)

    def ring(half_x, half_y, height):
        return np.column_stack([corners[:, 0] * half_x, corners[:, 1] * half_y, np.full(4, height)])

    def half_at(hz_query):  # outer half-sizes at a given height (linear taper)
        f = (hz_query + hz) / z
        return hx * (taper + (1.0 - taper) * f), hy * (taper + (1.0 - taper) * f)

    z_floor = -hz + floor
    ox_f, oy_f = half_at(z_floor)
    verts = np.concatenate(
        [
            ring(hx, hy, hz),  # 0-3 outer top
            ring(hx * taper, hy * taper, -hz),  # 4-7 outer bottom
            ring(hx - wall, hy - wall, hz),  # 8-11 inner top
            ring(ox_f - wall, oy_f - wall, z_floor),  # 12-15 inner floor
        ]
    )
    OT, OB, IT, IB = (list(range(k, k + 4)) for k in (0, 4, 8, 12))
    faces = []

    def quad(a, b, c, d):
        faces.extend([[a, b, c], [a, c, d]])

    quad(OB[3], OB[2], OB[1], OB[0])  # outer floor
    quad(IB[0], IB[1], IB[2], IB[3])  # inner floor
    for i in range(4):
        j = (i + 1) % 4
        quad(OB[i], OB[j], OT[j], OT[i])  # outer wall
        quad(OT[i], OT[j], IT[j], IT[i])  # rim
        quad(IT[i], IT[j], IB[j], IB[i])  # inner wall
    return trimesh.Trimesh(vertices=verts, faces=np.asarray(faces), process=True)


def make_box(
    x: float, y: float, z: float, *, wall: float = 0.01, floor: float | None = None,
    num_points=DEFAULT_NUM_POINTS, seed=0, name="box",
):
    """Open box (no lid), outer size ``x * y * z``, vertical walls of thickness ``wall``."""
    _check_positive(x=x, y=y, z=z, wall=wall)
    floor = wall if floor is None else floor
    mesh = _open_container_mesh(x, y, z, wall, floor, 1.0)
    return geometry_from_mesh(mesh, name, "box", num_points, seed, {"x": x, "y": y, "z": z, "wall": wall})


def make_basket(
    x: float, y: float, z: float, *, wall: float = 0.006, taper: float = 0.8, floor: float | None = None,
    num_points=DEFAULT_NUM_POINTS, seed=0, name="basket",
):
    """Open basket: outer opening ``x * y``, height ``z``, floor footprint ``taper`` times the opening."""
    _check_positive(x=x, y=y, z=z, wall=wall, taper=taper)
    if taper > 1.0:
        raise ValueError("taper must be in (0, 1]")
    floor = wall if floor is None else floor
    mesh = _open_container_mesh(x, y, z, wall, floor, taper)
    return geometry_from_mesh(
        mesh, name, "basket", num_points, seed, {"x": x, "y": y, "z": z, "wall": wall, "taper": taper}
    )


def _draw(rng: np.random.Generator, kind: str) -> dict:
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in DIM_RANGES[kind].items()}


def _nominal(kind: str) -> dict:
    return {k: 0.5 * (lo + hi) for k, (lo, hi) in DIM_RANGES[kind].items()}


def sample_cuboid(rng: np.random.Generator, *, num_points=DEFAULT_NUM_POINTS, name="cuboid"):
    """Cuboid with dims drawn from :data:`DIM_RANGES` (``rng`` also drives the surface samples)."""
    d = _draw(rng, "cuboid")
    return make_cuboid(d["x"], d["y"], d["z"], num_points=num_points, seed=rng, name=name)


def sample_sphere(rng: np.random.Generator, *, num_points=DEFAULT_NUM_POINTS, name="sphere"):
    d = _draw(rng, "sphere")
    return make_sphere(d["radius"], num_points=num_points, seed=rng, name=name)


def sample_cylinder(rng: np.random.Generator, *, axis: int = 1, num_points=DEFAULT_NUM_POINTS, name="cylinder"):
    d = _draw(rng, "cylinder")
    return make_cylinder(d["radius"], d["height"], axis=axis, num_points=num_points, seed=rng, name=name)


def sample_box(rng: np.random.Generator, *, num_points=DEFAULT_NUM_POINTS, name="box", **kwargs):
    d = _draw(rng, "box")
    return make_box(d["x"], d["y"], d["z"], num_points=num_points, seed=rng, name=name, **kwargs)


def sample_basket(rng: np.random.Generator, *, num_points=DEFAULT_NUM_POINTS, name="basket", **kwargs):
    d = _draw(rng, "basket")
    return make_basket(d["x"], d["y"], d["z"], num_points=num_points, seed=rng, name=name, **kwargs)


# ---------------------------------------------------------------------------- mesh files
def _read_trimesh(path: Path) -> trimesh.Trimesh:
    """Geometry only (vertices, faces) of any file trimesh reads; visuals and textures dropped.

    Textures are never needed: a mesh whose texture file is missing, or whose material cannot
    be decoded (e.g. Pillow absent), still yields its triangles.
    """
    # Materials are not even read: a missing texture file would otherwise make trimesh log a
    # traceback for every load.
    loaded = trimesh.load(str(path), skip_materials=True)
    parts = []
    if isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry[geom_name]
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                verts = trimesh.transform_points(np.asarray(geom.vertices), transform)
                parts.append((verts, np.asarray(geom.faces)))
    elif isinstance(loaded, trimesh.Trimesh):
        parts.append((np.asarray(loaded.vertices), np.asarray(loaded.faces)))
    if not parts:
        raise ValueError("no triangles in the file")
    verts, faces, offset = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + offset)
        offset += len(v)
    # a fresh mesh without visuals: nothing texture-related is ever touched again
    return trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces), process=True)


def load_mesh(
    path, scale: float = 1.0, name: str | None = None, *, num_points=DEFAULT_NUM_POINTS, seed=0
) -> ObjectGeometry:
    """Loads a mesh file (OBJ, PLY, STL, ... anything trimesh reads) as an :class:`ObjectGeometry`.

    The vertices are multiplied by ``scale`` and centred at the bounding-box centre; textures and
    materials are ignored (a missing texture file is fine). Normals: see
    :func:`geometry_from_mesh` (watertight meshes are re-oriented outward; non-watertight scans
    keep the winding of the file, which for the shipped scans points outward).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as a triangle mesh (message names the file).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        mesh = _read_trimesh(path)
        if len(mesh.faces) == 0:
            raise ValueError("no triangles in the file")
    except Exception as exc:  # one clear error, whatever trimesh raised
        raise ValueError(f"could not read a triangle mesh from {path}: {exc}") from exc
    if scale != 1.0:
        _check_positive(scale=scale)
        mesh.apply_scale(scale)
    name = path.stem if name is None else name
    return geometry_from_mesh(mesh, name, "mesh", num_points, seed, {"path": str(path), "scale": scale})


# ---------------------------------------------------------------------------- registry
_PROCEDURAL = {
    "cuboid": (make_cuboid, sample_cuboid),
    "sphere": (make_sphere, sample_sphere),
    "cylinder": (make_cylinder, sample_cylinder),
    "box": (make_box, sample_box),
    "basket": (make_basket, sample_basket),
}


def object_names() -> tuple[str, ...]:
    """Every name :func:`make_object` accepts."""
    return tuple(_PROCEDURAL) + tuple(SCANNED_OBJECTS)


def make_object(
    name: str,
    *,
    rng: np.random.Generator | None = None,
    objects_dir=None,
    num_points: int = DEFAULT_NUM_POINTS,
    seed=0,
) -> ObjectGeometry:
    """Builds a registry object (paper table 1 names plus ``"cylinder"``).

    Procedural names: with ``rng`` the dims are drawn from :data:`DIM_RANGES` (and ``rng``
    drives the surface samples); without, the mid-range dims are used and ``seed`` drives the
    samples. Scanned names (:data:`SCANNED_OBJECTS`) load ``<objects_dir>/<folder>/visual.ply``;
    ``objects_dir`` defaults to the environment variable ``SIGLONA_OBJECTS``.
    """
    if name in _PROCEDURAL:
        make, sample = _PROCEDURAL[name]
        if rng is not None:
            return sample(rng, num_points=num_points, name=name)
        return make(**_nominal(name), num_points=num_points, seed=seed, name=name)
    if name in SCANNED_OBJECTS:
        if objects_dir is None:
            objects_dir = os.environ.get(OBJECTS_ENV_VAR)
        if not objects_dir:
            raise FileNotFoundError(
                f"object {name!r} is a scanned mesh: pass objects_dir= or set ${OBJECTS_ENV_VAR} to the "
                f"folder holding {SCANNED_OBJECTS[name]}/{SCAN_FILE}"
            )
        path = Path(objects_dir) / SCANNED_OBJECTS[name] / SCAN_FILE
        return load_mesh(path, name=name, num_points=num_points, seed=seed if rng is None else rng)
    raise KeyError(f"unknown object {name!r}; known: {', '.join(object_names())}")
