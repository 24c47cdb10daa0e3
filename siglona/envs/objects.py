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

Scanned objects: the 26 household items of the paper's training set (:data:`SCANNED_OBJECTS`,
registry names = their ``obj_set`` folders, plus ``apple`` and ``sugar`` as in table 1), read
from a local folder or fetched into a cache on first use (:mod:`siglona.envs.scans`; the prefetch
command for offline machines is ``python -m siglona.envs.objects fetch [--dest DIR] [--source
DIR_OR_ARCHIVE]``, and ``... list`` shows what is where).

Any mesh file trimesh reads (OBJ, PLY, STL, ...) loads with :func:`load_mesh`: scaled, centred,
checked to be between :data:`MIN_EXTENT` and :data:`MAX_EXTENT` along its longest side, and
sampled once per process (:func:`load_mesh` keeps a cache keyed by file, scale, points and seed).
:func:`has_open_top` tells whether a mesh is a container open at +z.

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

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from . import scans
from .scans import OBJECTS_ENV_VAR, SCAN_FILES

__all__ = [
    "ObjectGeometry",
    "OBJECT_KINDS",
    "PAPER_OBJECTS",
    "PAPER_TASKS",
    "SCANNED_OBJECTS",
    "SCANNED_GROUP",
    "SCAN_GROUPS",
    "DIM_RANGES",
    "OBJECTS_ENV_VAR",
    "MIN_EXTENT",
    "MAX_EXTENT",
    "MESH_SUFFIXES",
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
    "check_extent",
    "has_open_top",
    "stand_on_end",
    "make_object",
    "object_names",
]

OBJECT_KINDS = ("cuboid", "sphere", "cylinder", "basket", "box", "mesh", "scan")
CONTAINER_KINDS = ("basket", "box")

#: The eight objects of paper table 1, in the table's column order.
PAPER_OBJECTS = ("cuboid", "apple", "sugar", "sphere", "conditioner", "shampoo", "basket", "box")
#: Task of each table-1 object as the paper's table groups them: short-axis grasp, long-axis grasp
#: or release into a container. The env assigns task types by the reference's rule instead
#: (:func:`siglona.envs.task.task_type`), under which the sugar box (0.176 m long, second side
#: 0.53 of that, lying) is a long-axis grasp, and a sphere (at most 0.08 m across) and the
#: conditioner (standing on its long side) short-axis ones.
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
#: Registry name -> item (``obj_set`` folder, a key of :data:`siglona.envs.scans.SCAN_FILES`):
#: every item under its own name, and table 1's ``apple`` and ``sugar`` as aliases.
SCANNED_OBJECTS = {**{name: name for name in SCAN_FILES}, "apple": "plastic_apple", "sugar": "sugar_box"}
#: The name that stands for all 26 items at once (each item once, aliases not repeated).
SCANNED_GROUP = "scanned"
#: A split of the 26 items into two halves of 13 for generalisation to unseen scans: each half
#: holds bowls, cups, boxes, bottles and fruit; the training half holds table 1's four scans.
SCANNED_TRAIN = ("plastic_apple", "sugar_box", "conditioner", "shampoo", "blue_cup", "bowl", "cleanser",
                 "clear_box", "green_bowl", "lipton_tea", "plastic_banana", "plastic_orange", "suger_1")
SCANNED_HELDOUT = tuple(n for n in SCAN_FILES if n not in SCANNED_TRAIN)
#: Names that stand for several scanned items at once, as one draw group.
SCAN_GROUPS = {SCANNED_GROUP: tuple(SCAN_FILES), "scanned_train": SCANNED_TRAIN, "scanned_heldout": SCANNED_HELDOUT}
#: Longest side of a mesh after its scale (metres): outside this range a file is refused, most
#: likely drawn in millimetres (or kilometres) rather than metres.
MIN_EXTENT, MAX_EXTENT = 0.01, 3.0
#: The suffixes a folder entry of an object set expands to.
MESH_SUFFIXES = (".ply", ".obj", ".stl")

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
        is_container: True for baskets, boxes and meshes declared (or detected) as containers:
            release targets.
        dims: the parameters the shape was built from (empty for meshes but ``scale``/``path``).
        mesh: the centred :class:`trimesh.Trimesh` the points were sampled from (for rendering).
        vertical: True for a primitive stood on end (:func:`stand_on_end`): its longest side is
            its z axis, which the env keeps up.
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
    vertical: bool = False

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

    Orientation: a mesh whose winding is consistent (watertight or not) is inverted as a whole if
    its signed volume is negative, and otherwise keeps the normals it was saved with; a watertight
    mesh with inconsistent winding is repaired by :func:`trimesh.repair.fix_normals` (per body).
    A mesh with neither (e.g. a scan with holes and flipped patches) keeps its own winding.
    The consistent case skips ``fix_normals``, whose graph search takes ~0.1-0.9 s on a 20k-face
    scan and leaves every shipped scan unchanged.
    """
    mesh = mesh.copy(include_cache=False) if hasattr(mesh, "copy") else mesh
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    if mesh.is_winding_consistent:
        if mesh.volume < 0:
            mesh.invert()
    elif mesh.is_watertight:
        trimesh.repair.fix_normals(mesh, multibody=True)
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
def _read_ascii_ply(path: Path):
    """``(vertices [V, 3], faces [F, 3])`` of an ASCII PLY whose first element is the vertices
    (scalar properties, x y z among them) and whose second is triangles (a leading vertex-index
    list of 3, any further properties ignored); None for any other layout (trimesh reads those).

    Parses each block with :func:`numpy.loadtxt` (~10x faster than trimesh's line-by-line ASCII
    reader, which takes ~0.4 s per ASCII scan of the training set).
    """
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply" or f.readline().split()[:2] != [b"format", b"ascii"]:
            return None
        elements: list[list] = []  # [name, count, [(property, is_list)]]
        while True:
            line = f.readline()
            if not line:
                return None
            tok = line.split()
            if not tok or tok[0] in (b"comment", b"obj_info"):
                continue
            if tok[0] == b"end_header":
                break
            if tok[0] == b"element" and len(tok) == 3:
                elements.append([tok[1], int(tok[2]), []])
            elif tok[0] == b"property" and elements:
                elements[-1][2].append((tok[-1], tok[1] == b"list"))
            else:
                return None
        if len(elements) < 2 or elements[0][0] != b"vertex" or elements[1][0] != b"face":
            return None
        vprops, fprops = elements[0][2], elements[1][2]
        names = [n for n, _ in vprops]
        if any(is_list for _, is_list in vprops) or not {b"x", b"y", b"z"} <= set(names):
            return None
        if not fprops or not fprops[0][1]:
            return None
        nv, nf = elements[0][1], elements[1][1]
        if nv == 0 or nf == 0:
            return None
        vlines = [f.readline() for _ in range(nv)]
        flines = [f.readline() for _ in range(nf)]
    try:
        v = np.loadtxt(vlines, dtype=np.float64, ndmin=2)
        fa = np.loadtxt(flines, dtype=np.int64, usecols=(0, 1, 2, 3), ndmin=2)
    except ValueError:
        return None
    if v.shape != (nv, len(names)):
        return None
    if fa.shape != (nf, 4) or not (fa[:, 0] == 3).all():
        return None
    if fa[:, 1:].min(initial=0) < 0 or fa[:, 1:].max(initial=0) >= nv:
        return None
    return v[:, [names.index(b"x"), names.index(b"y"), names.index(b"z")]], fa[:, 1:]


def _read_trimesh(path: Path) -> trimesh.Trimesh:
    """Geometry only (vertices, faces) of any file trimesh reads; visuals and textures dropped.

    Textures are never needed: a mesh whose texture file is missing, or whose material cannot
    be decoded (e.g. Pillow absent), still yields its triangles.
    """
    if path.suffix.lower() == ".ply":
        fast = _read_ascii_ply(path)
        if fast is not None:
            return trimesh.Trimesh(vertices=fast[0], faces=fast[1], process=True)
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


# (resolved path, size, mtime, scale, points, seed) -> geometry: each file is read and sampled once
# per process (the 26 scans take ~2-4 s to parse on a small CPU; every env built later reuses them).
_MESH_CACHE: dict[tuple, ObjectGeometry] = {}


def _copy_geometry(g: ObjectGeometry, **changes) -> ObjectGeometry:
    """A copy whose arrays the caller may modify (the trimesh mesh is shared, read it only)."""
    return dataclasses.replace(g, points=g.points.copy(), normals=g.normals.copy(), extents=g.extents.copy(),
                               dims=dict(g.dims), **changes)


def check_extent(extents, path, scale: float = 1.0) -> None:
    """Refuses a mesh whose longest side (after ``scale``) is outside [MIN_EXTENT, MAX_EXTENT] m,
    with one error naming the file, its extents and the ``scale`` that would fit."""
    ext = np.asarray(extents, dtype=np.float64)
    longest = float(ext.max())
    if MIN_EXTENT <= longest <= MAX_EXTENT:
        return
    size = " x ".join(f"{v:.4g}" for v in ext)
    if longest > MAX_EXTENT:
        hint = (f"give the file's unit as its scale, e.g. {{path: {path}, scale: 0.001}} for millimetres "
                "(0.01 for centimetres)")
    else:
        hint = f"give a larger scale (the file's unit in metres), e.g. {{path: {path}, scale: 10}}"
    raise ValueError(f"mesh {path}: extents {size} m after scale {scale:g} (longest {longest:.4g} m) are "
                     f"outside [{MIN_EXTENT}, {MAX_EXTENT}] m; {hint}")


def load_mesh(
    path, scale: float = 1.0, name: str | None = None, *, num_points=DEFAULT_NUM_POINTS, seed=0,
    container: bool = False, check_size: bool = True,
) -> ObjectGeometry:
    """Loads a mesh file (OBJ, PLY, STL, ... anything trimesh reads) as an :class:`ObjectGeometry`.

    The vertices are multiplied by ``scale`` and centred at the bounding-box centre; textures and
    materials are ignored (a missing texture file is fine). Normals: see
    :func:`geometry_from_mesh` (consistently wound meshes are oriented outward; others keep the
    winding of the file, which for the shipped scans points outward). The mesh keeps its own axes:
    its +z is up when the env places it. ``container=True`` makes it a release target (its
    opening, if any, should face +z; see :func:`has_open_top`).

    With an int ``seed`` the result is cached for the process (keyed by the file's path, size and
    modification time, ``scale``, ``num_points`` and ``seed``); a Generator seed samples afresh.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file cannot be read as a triangle mesh, or (``check_size``) its longest side
            after ``scale`` is outside [MIN_EXTENT, MAX_EXTENT] m (the message names the file).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"mesh file not found: {path}")
    _check_positive(scale=scale)
    name = path.stem if name is None else name
    kind = "mesh"
    key = None
    if isinstance(seed, (int, np.integer)):
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns, float(scale), int(num_points), int(seed))
        if key in _MESH_CACHE:
            g = _MESH_CACHE[key]
            if check_size:
                check_extent(g.extents, path, scale)
            return _copy_geometry(g, name=name, is_container=bool(container))
    try:
        mesh = _read_trimesh(path)
        if len(mesh.faces) == 0:
            raise ValueError("no triangles in the file")
    except Exception as exc:  # one clear error, whatever trimesh raised
        raise ValueError(f"could not read a triangle mesh from {path}: {exc}") from exc
    if scale != 1.0:
        mesh.apply_scale(scale)
    if check_size:
        check_extent(mesh.extents, path, scale)
    g = geometry_from_mesh(mesh, name, kind, num_points, seed, {"path": str(path), "scale": scale})
    if key is not None:
        _MESH_CACHE[key] = g
        g = _copy_geometry(g)
    g.is_container = bool(container)
    return g


# ---------------------------------------------------------------------------- containers, poses
def _ray_hits(origins: np.ndarray, direction: np.ndarray, tri: np.ndarray, chunk: int = 16) -> np.ndarray:
    """Distance along ``direction`` (unit, shared) from each origin [R, 3] to the nearest triangle
    of ``tri`` [F, 3, 3] (both sides count), inf where the ray misses (Moller-Trumbore)."""
    a = tri[:, 0]
    e1, e2 = tri[:, 1] - a, tri[:, 2] - a
    pvec = np.cross(direction, e2)  # [F, 3]
    det = np.einsum("fi,fi->f", e1, pvec)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    out = np.full(len(origins), np.inf)
    for s in range(0, len(origins), chunk):
        tvec = origins[s:s + chunk, None, :] - a[None]  # [r, F, 3]
        u = np.einsum("rfi,fi->rf", tvec, pvec) * inv
        qvec = np.cross(tvec, e1[None])
        v = np.einsum("i,rfi->rf", direction, qvec) * inv
        t = np.einsum("rfi,fi->rf", qvec, e2) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
        out[s:s + chunk] = np.where(hit, t, np.inf).min(axis=1)
    return out


def has_open_top(mesh: trimesh.Trimesh, *, grid: int = 7, min_depth: float = 0.5) -> bool:
    """Whether ``mesh`` (its +z up) is a container open at the top: a cavity under its opening.

    Rays cast straight down over the central half of the footprint (``grid`` x ``grid`` of them)
    must all hit the mesh (a floor: a tube or a ring is no container), the median hit must lie
    deeper than ``min_depth`` of the height below the top (a tray or a solid top is no
    container), and from a point a quarter of the way up from each deep hit towards the top, rays
    in 8 horizontal directions must all hit a wall (an L-shaped step is no container; at most 16
    such probes, evenly spread over the deep hits).
    """
    m = mesh
    lo, hi = np.asarray(m.bounds[0], dtype=np.float64), np.asarray(m.bounds[1], dtype=np.float64)
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    height = hi[2] - lo[2]
    if height <= 0:
        return False
    tri = np.asarray(m.triangles, dtype=np.float64)
    g = (np.arange(grid) + 0.5) / grid - 0.5  # in (-0.5, 0.5): the central half of each side
    gx, gy = np.meshgrid(centre[0] + g * half[0], centre[1] + g * half[1], indexing="ij")
    top = hi[2] + 0.1 * height + 1e-3
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], -1)
    t = _ray_hits(origins, np.array([0.0, 0.0, -1.0]), tri)
    if not np.isfinite(t).all():
        return False
    z_hit = top - t
    depth = (hi[2] - z_hit) / height
    if np.median(depth) < min_depth:
        return False
    deep = np.flatnonzero(depth >= min_depth)
    deep = deep[np.linspace(0, len(deep) - 1, min(len(deep), 16)).round().astype(int)]  # at most 16 probes
    inside = origins[deep].copy()
    inside[:, 2] = z_hit[deep] + 0.25 * (hi[2] - z_hit[deep])
    # only triangles that reach the probes' heights can stop a horizontal ray
    zt = tri[:, :, 2]
    near = (zt.max(1) >= inside[:, 2].min()) & (zt.min(1) <= inside[:, 2].max())
    for ang in np.arange(8) * (np.pi / 4):
        d = np.array([np.cos(ang), np.sin(ang), 0.0])
        if not np.isfinite(_ray_hits(inside, d, tri[near])).all():
            return False
    return True


# Proper rotation (a cyclic permutation of the axes) that turns object axis k into +z.
_AXIS_TO_Z = {
    0: np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    1: np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
    2: np.eye(3),
}


def stand_on_end(g: ObjectGeometry) -> ObjectGeometry:
    """``g`` rotated so that its longest side is its z axis (the env keeps z up): a primitive
    standing vertical, ``vertical=True``. Points, normals, extents and mesh are rotated alike."""
    R = _AXIS_TO_Z[int(g.longest_axis)]
    mesh = None
    if g.mesh is not None:
        mesh = g.mesh.copy()
        T = np.eye(4)
        T[:3, :3] = R
        mesh.apply_transform(T)
    extents = (np.abs(R) @ g.extents.astype(np.float64)).astype(np.float32)
    return dataclasses.replace(
        g, points=(g.points @ R.T.astype(np.float32)).astype(np.float32),
        normals=(g.normals @ R.T.astype(np.float32)).astype(np.float32), extents=extents,
        longest_axis=int(np.argmax(extents)), dims={**g.dims, "vertical": True}, mesh=mesh, vertical=True)


# ---------------------------------------------------------------------------- registry
_PROCEDURAL = {
    "cuboid": (make_cuboid, sample_cuboid),
    "sphere": (make_sphere, sample_sphere),
    "cylinder": (make_cylinder, sample_cylinder),
    "box": (make_box, sample_box),
    "basket": (make_basket, sample_basket),
}


def object_names() -> tuple[str, ...]:
    """Every name :func:`make_object` accepts: the procedural shapes, then the scanned items."""
    return tuple(_PROCEDURAL) + tuple(SCANNED_OBJECTS)


def make_object(
    name: str,
    *,
    rng: np.random.Generator | None = None,
    objects_dir=None,
    num_points: int = DEFAULT_NUM_POINTS,
    seed=0,
) -> ObjectGeometry:
    """Builds a registry object (:func:`object_names`).

    Procedural names: with ``rng`` the dims are drawn from :data:`DIM_RANGES` (and ``rng``
    drives the surface samples); without, the mid-range dims are used and ``seed`` drives the
    samples. Scanned names (:data:`SCANNED_OBJECTS`) load the item's file from the folder that
    :func:`siglona.envs.scans.resolve_objects_dir` picks (``objects_dir``, ``$SIGLONA_OBJECTS``,
    ``../shared/objects`` of a checkout, else the user cache, filled on first use); a scan keeps
    the upright pose it was scanned in and is never a container.
    """
    if name in _PROCEDURAL:
        make, sample = _PROCEDURAL[name]
        if rng is not None:
            return sample(rng, num_points=num_points, name=name)
        return make(**_nominal(name), num_points=num_points, seed=seed, name=name)
    if name in SCANNED_OBJECTS:
        path = scans.scan_path(SCANNED_OBJECTS[name], objects_dir)
        g = load_mesh(path, name=name, num_points=num_points, seed=seed if rng is None else rng)
        g.kind = "scan"
        g.dims["item"] = SCANNED_OBJECTS[name]
        return g
    raise KeyError(f"unknown object {name!r}; known: {', '.join(object_names())}")


if __name__ == "__main__":
    raise SystemExit(scans.main())
