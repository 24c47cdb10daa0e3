"""Object geometry: procedural shapes, containers, mesh loading, size check, open tops, registry,
scanned extents."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from siglona.envs import objects as ob
from siglona.transforms import compute_sigma_points

SHARED_OBJECTS = Path(__file__).resolve().parents[1].parent / "shared" / "objects"
needs_scans = pytest.mark.skipif(not SHARED_OBJECTS.is_dir(), reason="../shared/objects not present")

# FACTS.md, "Objects": extents of the scanned items (m)
FACTS_EXTENTS = {
    "apple": (0.077, 0.077, 0.073),
    "sugar": (0.177, 0.093, 0.046),
    "conditioner": (0.066, 0.040, 0.163),
    "shampoo": (0.043, 0.169, 0.064),
}


def check_geometry(g, n=1000):
    assert g.points.shape == (n, 3) and g.normals.shape == (n, 3)
    assert g.points.dtype == np.float32 and g.normals.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=1), 1.0, atol=1e-5)
    # origin at the bounding-box centre, points inside the box
    lo, hi = g.points.min(0), g.points.max(0)
    assert np.all(lo >= -g.extents / 2 - 1e-6) and np.all(hi <= g.extents / 2 + 1e-6)
    np.testing.assert_allclose(g.mesh.bounds.mean(0), 0.0, atol=1e-7)
    assert g.longest_axis == int(np.argmax(g.extents))
    np.testing.assert_array_equal(g.longest_axis_vector, np.eye(3)[g.longest_axis])


def test_cuboid_dims_normals_and_area_weighting():
    g = ob.make_cuboid(0.05, 0.18, 0.04, seed=0)
    check_geometry(g)
    np.testing.assert_allclose(g.extents, [0.05, 0.18, 0.04], atol=1e-7)
    assert g.longest_axis == 1 and not g.is_container and g.kind == "cuboid"
    # every normal is a face axis pointing out of the face the point lies on
    axis = np.abs(g.normals).argmax(1)
    side = np.sign(g.normals[np.arange(1000), axis])
    coord = g.points[np.arange(1000), axis]
    np.testing.assert_allclose(coord * side, g.extents[axis] / 2, atol=1e-6)
    # area weighting: the share of points per axis follows the face areas
    x, y, z = g.extents
    areas = np.array([y * z, x * z, x * y])
    np.testing.assert_allclose(np.bincount(axis, minlength=3) / 1000, areas / areas.sum(), atol=0.04)


def test_sampling_is_deterministic_for_a_seed():
    a = ob.make_sphere(0.03, seed=5)
    b = ob.make_sphere(0.03, seed=5)
    c = ob.make_sphere(0.03, seed=6)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    r1, r2 = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(ob.sample_cuboid(r1).points, ob.sample_cuboid(r2).points)


def test_sphere_and_cylinder():
    s = ob.make_sphere(0.03, num_points=500)
    check_geometry(s, 500)
    np.testing.assert_allclose(np.linalg.norm(s.points, axis=1), 0.03, atol=0.03 * 0.01)
    assert (np.sum(s.points * s.normals, 1) > 0).all()  # outward
    c = ob.make_cylinder(0.025, 0.18)
    check_geometry(c)
    np.testing.assert_allclose(c.extents, [0.05, 0.18, 0.05], atol=1e-6)
    assert c.longest_axis == 1
    radial = c.points[:, [0, 2]]
    side = np.abs(c.normals[:, 1]) < 1e-6
    assert side.mean() > 0.7  # most area is on the side
    assert (np.sum(radial[side] * c.normals[side][:, [0, 2]], 1) > 0).all()
    upright = ob.make_cylinder(0.025, 0.18, axis=2)
    assert upright.longest_axis == 2


@pytest.mark.parametrize("kind", ["box", "basket"])
def test_open_container_faces_and_normals(kind):
    make = ob.make_box if kind == "box" else ob.make_basket
    wall = 0.01
    g = make(0.18, 0.24, 0.14, wall=wall, num_points=4000, seed=1)
    check_geometry(g, 4000)
    assert g.is_container and g.kind == kind and g.mesh.is_watertight
    np.testing.assert_allclose(g.extents, [0.18, 0.24, 0.14], atol=1e-6)
    p, n = g.points, g.normals
    hz = 0.07
    top = np.abs(p[:, 2] - hz) < 1e-6
    bottom = np.abs(p[:, 2] + hz) < 1e-6
    inner_floor = np.abs(p[:, 2] - (-hz + wall)) < 1e-6
    # no lid: nothing on the top plane but the thin rim, whose normal is +z
    assert top.mean() < 0.05 and np.all(n[top, 2] > 0.999)
    assert np.all((np.abs(p[top, 0]) >= 0.09 - wall - 1e-6) | (np.abs(p[top, 1]) >= 0.12 - wall - 1e-6))
    assert np.all(n[bottom, 2] < -0.999)  # outer floor faces down
    assert inner_floor.sum() > 100 and np.all(n[inner_floor, 2] > 0.999)  # inner floor faces up
    # walls: outer faces point away from the vertical axis, inner faces towards it (into the cavity)
    walls = ~(top | bottom | inner_floor)
    radial = np.sum(p[walls, :2] * n[walls, :2], 1)
    outward, inward = radial > 0, radial < 0
    assert outward.sum() > 500 and inward.sum() > 500
    # normalised by the outer half-size at the point's height (the basket's walls flare)
    taper = 1.0 if kind == "box" else 0.8
    scale = taper + (1.0 - taper) * (p[walls, 2] + hz) / (2 * hz)
    horiz = np.max(np.abs(p[walls, :2]) / (np.array([0.09, 0.12]) * scale[:, None]), 1)
    np.testing.assert_allclose(horiz[outward], 1.0, atol=1e-5)  # outward normals: the outer skin
    assert horiz[inward].max() < 1.0 - wall / 0.12 + 1e-3  # inward normals: the inner skin
    if kind == "basket":
        # flared walls: the outer wall normals tilt downwards
        assert np.all(n[walls][outward, 2] < -0.01)


def test_container_interior_is_visible_from_above():
    """A camera looking down into the opening sees the inner floor and the far inner wall."""
    g = ob.make_box(0.18, 0.24, 0.14, num_points=3000, seed=2)
    # camera 0.6 m above the box, looking straight down (camera z = -object z), OpenCV axes
    R_cam_obj = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    p_c = (g.points - [0.0, 0.0, 0.6]) @ R_cam_obj.T
    n_c = g.normals @ R_cam_obj.T
    _, valid, vis, _ = compute_sigma_points(torch.tensor(p_c[None]), torch.tensor(n_c[None]), 1.0)
    vis = vis[0].numpy()
    assert valid.all()
    inner_floor = np.abs(g.points[:, 2] - (-0.07 + 0.01)) < 1e-6
    assert vis[inner_floor].all()
    assert not vis[np.abs(g.points[:, 2] + 0.07) < 1e-6].any()  # the outer floor is hidden


def test_sample_functions_stay_in_ranges():
    rng = np.random.default_rng(0)
    for _ in range(5):
        c = ob.sample_cuboid(rng, num_points=50)
        assert 0.04 <= c.extents[0] <= 0.06 and 0.15 <= c.extents[1] <= 0.20 and 0.04 <= c.extents[2] <= 0.06
        s = ob.sample_sphere(rng, num_points=50)
        assert 0.04 - 1e-3 <= s.extents.max() <= 0.08
        y = ob.sample_cylinder(rng, num_points=50)
        assert 0.15 <= y.extents[1] <= 0.20 and 0.04 - 1e-3 <= y.extents[0] <= 0.06
        for box in (ob.sample_box(rng, num_points=50), ob.sample_basket(rng, num_points=50)):
            x, yy, z = box.extents
            assert 0.15 <= x <= 0.20 and 0.15 <= yy <= 0.30 and 0.10 <= z <= 0.20


def test_load_mesh_formats_scale_centre_and_errors(tmp_path):
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    box.apply_translation([1.0, 2.0, 3.0])
    for ext in ("obj", "ply", "stl"):
        path = tmp_path / f"box.{ext}"
        box.export(path)
        g = ob.load_mesh(path, scale=2.0, num_points=200)
        check_geometry(g, 200)
        assert g.kind == "mesh" and g.name == "box"
        np.testing.assert_allclose(g.extents, [0.2, 0.4, 0.6], atol=1e-6)
        assert (np.sum(g.points * g.normals, 1) > 0).all()
    # inverted winding on a watertight mesh is fixed to outward
    inv = box.copy()
    inv.invert()
    inv.export(tmp_path / "inv.stl")
    g = ob.load_mesh(tmp_path / "inv.stl", num_points=200)
    assert (np.sum(g.points * g.normals, 1) > 0).all()
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        ob.load_mesh(tmp_path / "nope.ply")
    bad = tmp_path / "garbage.ply"
    bad.write_bytes(b"this is not a mesh\n\x00\x01")
    with pytest.raises(ValueError, match="garbage.ply"):
        ob.load_mesh(bad)


def test_missing_texture_does_not_stop_loading(tmp_path):
    mesh = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    path = tmp_path / "tex.obj"
    lines = ["mtllib missing.mtl", "usemtl textured"]
    lines += [f"v {x} {y} {z}" for x, y, z in mesh.vertices]
    lines += ["vt 0 0", "vt 1 0", "vt 0 1"]
    lines += [f"f {a + 1}/1 {b + 1}/2 {c + 1}/3" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    g = ob.load_mesh(path, num_points=100)
    np.testing.assert_allclose(g.extents, 0.1, atol=1e-6)


def test_to_torch():
    g = ob.make_cuboid(0.05, 0.17, 0.05, num_points=64)
    p, n = g.to_torch("cpu")
    assert p.shape == (64, 3) and p.dtype == torch.float32 and torch.equal(p, torch.from_numpy(g.points))
    assert n.device.type == "cpu"


def test_registry_names_and_errors(tmp_path):
    assert set(ob.PAPER_OBJECTS) <= set(ob.object_names())
    assert set(ob.PAPER_TASKS) == set(ob.PAPER_OBJECTS)
    # every scanned item under its obj_set folder name, and table 1's two aliases
    assert set(ob.SCANNED_OBJECTS) == set(ob.SCAN_FILES) | {"apple", "sugar"} and len(ob.SCAN_FILES) == 26
    assert ob.SCANNED_OBJECTS["apple"] == "plastic_apple" and ob.SCANNED_OBJECTS["sugar"] == "sugar_box"
    for name in ("cuboid", "sphere", "basket", "box", "cylinder"):
        g = ob.make_object(name, num_points=100)
        assert g.name == name and g.is_container == (name in ("basket", "box"))
    g = ob.make_object("cuboid", rng=np.random.default_rng(1), num_points=100)
    assert 0.15 <= g.extents[1] <= 0.20
    with pytest.raises(KeyError, match="unknown object"):
        ob.make_object("teapot")
    # an objects_dir without the item: one error naming the missing file and the fetch command
    with pytest.raises(FileNotFoundError, match=r"plastic_apple/visual\.ply.*objects fetch"):
        ob.make_object("apple", objects_dir=tmp_path)


@needs_scans
@pytest.mark.parametrize("name", list(FACTS_EXTENTS))
def test_scanned_objects_match_facts_extents(name):
    g = ob.make_object(name, objects_dir=SHARED_OBJECTS, num_points=1000)
    check_geometry(g)
    assert g.kind == "scan" and not g.is_container and not g.vertical
    # the dense visual scans sit within 2.5 mm of the FACTS.md extents (which match the
    # coarse collision hulls within 0.5 mm, see below)
    np.testing.assert_allclose(g.extents, FACTS_EXTENTS[name], atol=2.5e-3)
    hull = ob.load_mesh(SHARED_OBJECTS / ob.SCANNED_OBJECTS[name] / "collision.obj", num_points=100)
    np.testing.assert_allclose(hull.extents, FACTS_EXTENTS[name], atol=0.6e-3)
    # outward normals: points on the far side of the centroid face away from it
    d = g.points - g.points.mean(0)
    assert (np.sum(d * g.normals, 1) > 0).mean() > 0.95


def _box_file(tmp_path, extents, name="box_mm.stl"):
    path = tmp_path / name
    trimesh.creation.box(extents=extents).export(path)
    return path


def test_size_check_refuses_a_millimetre_mesh_and_scale_fixes_it(tmp_path):
    """A 40 x 180 x 60 mm box drawn in millimetres: 180 'm' long, refused with its name, extents
    and the scale to give; at scale 0.001 it is the 0.04 x 0.18 x 0.06 m box."""
    path = _box_file(tmp_path, (40.0, 180.0, 60.0))
    with pytest.raises(ValueError) as err:
        ob.load_mesh(path, num_points=100)
    msg = str(err.value)
    assert "box_mm.stl" in msg and "40 x 180 x 60" in msg and "scale: 0.001" in msg
    g = ob.load_mesh(path, scale=0.001, num_points=500)
    check_geometry(g, 500)
    np.testing.assert_allclose(g.extents, [0.04, 0.18, 0.06], atol=1e-7)
    # surface samples of the scaled box lie on its faces: |coordinate| = half extent on one axis
    on_face = np.isclose(np.abs(g.points), g.extents / 2, atol=1e-6).any(1)
    assert on_face.all()
    # too small: 5 mm at scale 1
    tiny = _box_file(tmp_path, (0.005, 0.004, 0.003), "tiny.obj")
    with pytest.raises(ValueError, match=r"tiny\.obj.*longest 0\.005 m.*larger scale"):
        ob.load_mesh(tiny)
    # the bounds themselves pass
    assert ob.load_mesh(_box_file(tmp_path, (3.0, 1.0, 1.0), "big.ply"), num_points=10).extents.max() == 3.0
    with pytest.raises(ValueError, match="scale must be a positive length"):
        ob.load_mesh(path, scale=-0.001)


def test_mesh_cache_returns_equal_independent_copies(tmp_path):
    path = _box_file(tmp_path, (0.1, 0.2, 0.3), "c.obj")
    a = ob.load_mesh(path, num_points=200, seed=3)
    b = ob.load_mesh(path, num_points=200, seed=3, name="other", container=True)
    np.testing.assert_array_equal(a.points, b.points)
    assert b.name == "other" and b.is_container and not a.is_container
    b.points[:] = 0.0  # the caller's copy: the cache is untouched
    c = ob.load_mesh(path, num_points=200, seed=3)
    np.testing.assert_array_equal(a.points, c.points)
    # another seed samples afresh
    assert not np.array_equal(ob.load_mesh(path, num_points=200, seed=4).points, a.points)


@needs_scans
def test_ascii_ply_reader_matches_trimesh():
    """The fast ASCII PLY path gives trimesh's triangles (same corners, up to float32 rounding)."""
    path = SHARED_OBJECTS / "conditioner" / "visual.ply"
    v, f = ob._read_ascii_ply(path)
    ref = trimesh.load(str(path), skip_materials=True, process=False)
    assert len(f) == len(ref.faces) == 18000
    mine = np.sort(v[f].reshape(len(f), 9), axis=0)
    theirs = np.sort(np.asarray(ref.vertices)[ref.faces].reshape(len(f), 9), axis=0)
    np.testing.assert_allclose(mine, theirs, atol=1e-7)
    assert ob._read_ascii_ply(SHARED_OBJECTS / "blue_cup" / "visual.ply") is None  # binary: trimesh's


def test_ascii_ply_of_trimesh_and_a_quad_file(tmp_path):
    """trimesh's own ASCII export takes the fast path; a quad face falls back to trimesh."""
    box = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    path = tmp_path / "ascii.ply"
    path.write_bytes(trimesh.exchange.ply.export_ply(box, encoding="ascii"))
    v, f = ob._read_ascii_ply(path)
    np.testing.assert_allclose(v[f], box.vertices[box.faces], atol=1e-7)
    quad = tmp_path / "quad.ply"
    # a pyramid on a square base: one quad, four triangles
    quad.write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
                    "property float z\nelement face 5\nproperty list uchar int vertex_indices\nend_header\n"
                    "0 0 0\n0.1 0 0\n0.1 0.1 0\n0 0.1 0\n0.05 0.05 0.2\n"
                    "4 3 2 1 0\n3 0 1 4\n3 1 2 4\n3 2 3 4\n3 3 0 4\n")
    assert ob._read_ascii_ply(quad) is None
    g = ob.load_mesh(quad, num_points=50)  # trimesh triangulates it
    np.testing.assert_allclose(g.extents, [0.1, 0.1, 0.2], atol=1e-7)
    assert len(g.mesh.faces) == 6 and g.mesh.is_watertight


def test_open_top_detection():
    assert ob.has_open_top(ob.make_box(0.18, 0.24, 0.14).mesh)
    assert ob.has_open_top(ob.make_basket(0.16, 0.2, 0.12).mesh)
    assert not ob.has_open_top(trimesh.creation.box(extents=(0.18, 0.24, 0.14)))  # solid
    assert not ob.has_open_top(ob.make_sphere(0.04).mesh)
    # a tube has no floor under its opening
    assert not ob.has_open_top(trimesh.creation.annulus(r_min=0.04, r_max=0.05, height=0.1))
    # a shallow tray: the floor is not deeper than half the height
    assert not ob.has_open_top(ob.make_box(0.2, 0.2, 0.04, wall=0.005, floor=0.03).mesh)
    # an L-shaped step: deep on one side but no walls around the low part
    step = trimesh.util.concatenate([trimesh.creation.box(extents=(0.1, 0.2, 0.02)),
                                     trimesh.creation.box(extents=(0.1, 0.2, 0.2),
                                                          transform=trimesh.transformations.translation_matrix(
                                                              [0.1, 0.0, 0.09]))])
    assert not ob.has_open_top(step)
    # the box upside down (opening at -z) is no container either
    flipped = ob.make_box(0.18, 0.24, 0.14).mesh.copy()
    flipped.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
    assert not ob.has_open_top(flipped)


def test_stand_on_end_rotates_points_normals_and_extents():
    g = ob.make_cuboid(0.05, 0.18, 0.04, num_points=300)
    s = ob.stand_on_end(g)
    assert s.vertical and not g.vertical
    # y (the longest side) becomes z by a proper rotation: (x, y, z) -> (z, x, y)
    np.testing.assert_allclose(s.extents, [0.04, 0.05, 0.18], atol=1e-7)
    np.testing.assert_allclose(s.points, g.points[:, [2, 0, 1]], atol=1e-7)
    np.testing.assert_allclose(s.normals, g.normals[:, [2, 0, 1]], atol=1e-7)
    assert s.longest_axis == 2
    np.testing.assert_allclose(s.mesh.extents, s.extents, atol=1e-7)
