"""Object sets: the paper's default mix, entry syntax (own meshes, folders, mappings), placement and
task-type rules, draw probabilities, evaluation entries, and a user's container in the env."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from hydra import compose, initialize_config_dir

from siglona.config import from_dict
from siglona.envs import objects as ob
from siglona.envs.object_bank import MIXES, ObjectBank, ObjectSetConfig, parse_entries, single_object_entries
from siglona.envs.task import TASK_LONG, TASK_RELEASE, TASK_SHORT, task_type

CONF = str(Path(__file__).resolve().parents[1] / "conf")
SHARED_OBJECTS = Path(__file__).resolve().parents[1].parent / "shared" / "objects"
needs_scans = pytest.mark.skipif(not SHARED_OBJECTS.is_dir(), reason="../shared/objects not present")


def reference_task(ext, container, rot=None, aperture=0.12):
    """The reference's rule in float64 NumPy: release for containers; long = lying (the longest
    side, turned by the resting rotation ``rot``, within 60 degrees of horizontal) AND longest >
    aperture AND second-longest / longest <= 0.6; short otherwise."""
    ext = np.asarray(ext, dtype=np.float64)
    e = np.sort(ext)[::-1]
    if container:
        return TASK_RELEASE
    axis = np.eye(3)[int(np.argmax(ext))]
    up = (np.eye(3) if rot is None else np.asarray(rot, dtype=np.float64)) @ axis
    lying = abs(up[2]) < 0.5
    long = lying and e[0] > aperture and not (e[1] / e[0] > 0.6)
    return TASK_LONG if long else TASK_SHORT


def _compose(*overrides):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["device=cpu", *overrides])


def _write_box(path: Path, extents, transform=None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=extents, transform=transform).export(path)
    return path


def _write_cup(path: Path, scale=1.0) -> Path:
    """An open-top cup (outer 0.09 x 0.09 x 0.1 m) as a mesh file, in units of 1 / scale metres."""
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = ob.make_box(0.09, 0.09, 0.1, wall=0.006).mesh.copy()
    mesh.apply_scale(1.0 / scale)
    mesh.export(path)
    return path


# ---------------------------------------------------------------------------- task-type rule
def test_task_type_rule_on_constructed_extents():
    cases = [  # extents (object frame, +z up at rest), container
        ((0.05, 0.18, 0.05), False),   # lying long cuboid: long
        ((0.05, 0.05, 0.18), False),   # the same stood on end: short
        ((0.066, 0.039, 0.162), False),  # an upright bottle (the scanned conditioner): short
        ((0.13, 0.079, 0.05), False),  # ratio 0.608: isotropic, short
        ((0.13, 0.077, 0.05), False),  # ratio 0.592: long
        ((0.11, 0.03, 0.03), False),   # fits the aperture: short
        ((0.08, 0.08, 0.08), False),   # sphere-like: short
        ((0.2, 0.3, 0.15), True),      # container: release
        ((0.05, 0.05, 0.18), True),    # container flag wins
        ((0.121, 0.05, 0.04), False),  # just over the aperture: long
    ]
    ext = torch.tensor([c[0] for c in cases])
    cont = torch.tensor([c[1] for c in cases])
    got = task_type(ext, cont, 0.12).tolist()
    assert got == [reference_task(*c) for c in cases]
    assert got == [TASK_LONG, TASK_SHORT, TASK_SHORT, TASK_SHORT, TASK_LONG, TASK_SHORT, TASK_SHORT,
                   TASK_RELEASE, TASK_RELEASE, TASK_LONG]
    # the resting rotation decides what lies: the bottle on its side (x up) and the lying cuboid
    # turned upright (y up); tilted 65 degrees from upright the bottle lies, at 55 it stands
    def rot_x(a):
        c, s_ = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])

    def rot_z(a):
        c, s_ = np.cos(a), np.sin(a)
        return np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])

    x_up = np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=np.float64)  # object z -> world x
    rots = [rot_z(0.7) @ x_up, rot_x(np.pi / 2), rot_x(np.radians(65.0)), rot_x(np.radians(55.0))]
    exts = [(0.066, 0.039, 0.162), (0.05, 0.18, 0.05), (0.066, 0.039, 0.162), (0.066, 0.039, 0.162)]
    R = torch.tensor(np.stack(rots), dtype=torch.float32)
    got = task_type(torch.tensor(exts), torch.zeros(4, dtype=torch.bool), 0.12, R).tolist()
    assert got == [reference_task(e, False, r) for e, r in zip(exts, rots)]
    assert got == [TASK_LONG, TASK_SHORT, TASK_LONG, TASK_SHORT]


# ---------------------------------------------------------------------------- the default mix
@needs_scans
def test_default_siglona_set_is_the_paper_mix():
    cfg = _compose("task.objects.variants=2")
    ocfg = from_dict(ObjectSetConfig, cfg.task.objects, "task.objects")
    assert ocfg.mix == "paper" and ocfg.names == [] and ocfg.vertical_prob == 0.01 and not ocfg.random_up_axis
    bank = ObjectBank(ocfg, "cpu")
    assert bank.group_labels == ["cuboid", "sphere", "cylinder", "scanned", "box", "basket"]
    kinds = [g.kind for g in bank.geometries]
    scans = [i for i, k in enumerate(kinds) if k == "scan"]
    assert sorted(bank.names[i] for i in scans) == sorted(ob.SCAN_FILES)  # all 26, each once
    # 2 variants of each primitive, and a standing copy of each cuboid / cylinder variant
    assert kinds.count("cuboid") == 4 and kinds.count("cylinder") == 4 and kinds.count("sphere") == 2
    assert kinds.count("box") == 2 and kinds.count("basket") == 2 and len(bank) == 26 + 14
    cont = bank.is_container.numpy()
    assert [k for k, c in zip(kinds, cont) if c] and {k for k, c in zip(kinds, cont) if c} == {"box", "basket"}
    vert = bank.is_vertical.numpy()
    assert {kinds[i] for i in np.flatnonzero(vert)} == {"cuboid", "cylinder"} and vert.sum() == 4
    # scanned items upright: never stood on end, always z up, with the file's own extents
    n = len(bank)
    obj = torch.arange(n)
    assert (bank.up_axis_from(obj, torch.linspace(0, 0.999, n)) == 2).all()
    for i in scans:
        assert not vert[i] and not cont[i]
        item = ob.SCANNED_OBJECTS[bank.names[i]]
        ref = ob.load_mesh(SHARED_OBJECTS / item / ob.SCAN_FILES[item][0], num_points=10)
        np.testing.assert_allclose(bank.extents[i].numpy(), ref.extents, atol=1e-7)
    # the env's task types follow the rule, scans included: the lying shampoo and sugar box long,
    # the upright conditioner, cleanser and glue short, as the apple and the bowl
    tt = bank.task_type(obj, 0.12).tolist()
    assert tt == [reference_task(bank.extents[i].numpy(), cont[i]) for i in range(n)]
    by_name = {bank.names[i]: tt[i] for i in scans}
    assert by_name["shampoo"] == TASK_LONG and by_name["sugar_box"] == TASK_LONG
    assert by_name["conditioner"] == by_name["cleanser"] == by_name["glue_2"] == TASK_SHORT
    assert by_name["plastic_apple"] == TASK_SHORT and by_name["bowl"] == TASK_SHORT
    # the standing copies of cuboids and cylinders are short by the same rule
    assert all(tt[i] == TASK_SHORT for i in np.flatnonzero(vert))


@needs_scans
def test_draw_probabilities_per_group():
    """Inverse-CDF draws over a fine grid of u reproduce the closed-form shares: each graspable
    group (cuboid, sphere, cylinder, scanned) 1/4; inside cuboid / cylinder the standing copies
    1 % of it; the two container groups 1/2 each."""
    v = 3
    bank = ObjectBank(ObjectSetConfig(variants=v), "cpu")
    m = 200_000
    u = (torch.arange(m, dtype=torch.float64) + 0.5) / m
    u = u.float()
    names = np.array([g.kind for g in bank.geometries])
    vert = bank.is_vertical.numpy()
    grasp = np.bincount(bank.sample_from(torch.zeros(m, dtype=torch.bool), u).numpy(), minlength=len(bank)) / m
    cont = np.bincount(bank.sample_from(torch.ones(m, dtype=torch.bool), u).numpy(), minlength=len(bank)) / m
    expect = np.zeros(len(bank))
    for k in ("cuboid", "cylinder"):
        expect[(names == k) & ~vert] = 0.25 * 0.99 / v
        expect[(names == k) & vert] = 0.25 * 0.01 / v
    expect[names == "sphere"] = 0.25 / v
    expect[names == "scan"] = 0.25 / 26
    np.testing.assert_allclose(grasp, expect, atol=2e-5)
    expect_c = np.where(np.isin(names, ["box", "basket"]), 0.5 / v, 0.0)
    np.testing.assert_allclose(cont, expect_c, atol=2e-5)


def test_procedural_mix_is_one_override_and_names_add_to_it(tmp_path):
    cfg = _compose("task.objects.mix=procedural", "task.objects.variants=1")
    bank = ObjectBank(from_dict(ObjectSetConfig, cfg.task.objects, "task.objects"), "cpu")
    assert bank.group_labels == list(MIXES["procedural"])
    assert {g.kind for g in bank.geometries} == {"cuboid", "sphere", "cylinder", "box", "basket"}
    mesh = _write_box(tmp_path / "brick.obj", (0.2, 0.1, 0.05))
    cfg = _compose("task.objects.mix=procedural", "task.objects.variants=1", f"task.objects.names=[{mesh}]")
    bank = ObjectBank(from_dict(ObjectSetConfig, cfg.task.objects, "task.objects"), "cpu")
    assert bank.group_labels[-1] == "brick" and bank.names[5] == "brick"  # first of its group: index 5
    np.testing.assert_allclose(bank.extents[5].numpy(), [0.2, 0.1, 0.05], atol=1e-7)


# ---------------------------------------------------------------------------- own objects
def test_own_meshes_folders_and_mappings(tmp_path):
    folder = tmp_path / "meshes"
    _write_box(folder / "a.ply", (0.05, 0.05, 0.05))
    _write_box(folder / "b.stl", (0.1, 0.2, 0.1))
    _write_cup(folder / "c.obj")
    (folder / "notes.txt").write_text("not a mesh")
    mm = _write_box(tmp_path / "mm" / "long.obj", (40.0, 180.0, 60.0))
    cfg = ObjectSetConfig(mix="none", names=[str(folder), {"path": str(mm), "scale": 0.001, "name": "rod"},
                                             {"path": str(folder / "c.obj"), "container": "auto", "name": "cup"}],
                          num_points=200)
    bank = ObjectBank(cfg, "cpu")
    # first object of each group first, then the rest of the folder
    assert bank.names == ["a", "rod", "cup", "b", "c"]
    assert bank.group.tolist() == [0, 1, 2, 0, 0] and bank.group_labels[0] == str(folder)
    np.testing.assert_allclose(bank.extents[1].numpy(), [0.04, 0.18, 0.06], atol=1e-7)
    # c.obj from the folder entry is not a container (the default), the same file as "cup" is (auto)
    assert bank.is_container.tolist() == [False, False, True, False, False]
    assert bank.task_type(torch.arange(5), 0.12).tolist() == [TASK_SHORT, TASK_LONG, TASK_RELEASE, TASK_LONG,
                                                               TASK_SHORT]
    # no standing copies of meshes: they keep the file's +z up
    assert not bank.is_vertical.any()


def test_millimetre_mesh_refused_in_a_set_with_its_name(tmp_path):
    mm = _write_box(tmp_path / "part_mm.stl", (40.0, 180.0, 60.0))
    with pytest.raises(ValueError, match=r"part_mm\.stl: extents 40 x 180 x 60 m.*scale: 0\.001"):
        ObjectBank(ObjectSetConfig(mix="none", names=[str(mm)], num_points=50), "cpu")


def test_entry_errors_name_the_key_and_entry(tmp_path):
    with pytest.raises(KeyError, match=r"task\.objects\.names\[1\]: 'teapot' is neither a known object"):
        parse_entries(["cuboid", "teapot"])
    with pytest.raises(FileNotFoundError, match=r"names\[0\]: mesh file or folder .*nope\.obj does not exist"):
        parse_entries([str(tmp_path / "nope.obj")])
    with pytest.raises(ValueError, match=r"names\[0\]: unknown key\(s\) colour"):
        parse_entries([{"path": "x.obj", "colour": "red"}])
    with pytest.raises(ValueError, match=r"names\[0\]: an entry mapping needs path"):
        parse_entries([{"scale": 0.001}])
    mesh = _write_box(tmp_path / "m.obj", (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match=r"scale must be a positive number, got 0"):
        parse_entries([{"path": str(mesh), "scale": 0}])
    with pytest.raises(ValueError, match=r"container must be true, false or auto, got 'yes'"):
        parse_entries([{"path": str(mesh), "container": "yes"}])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty holds no \.ply / \.obj / \.stl file"):
        parse_entries([str(tmp_path / "empty")])
    with pytest.raises(ValueError, match="task.objects.mix must be one of paper, paper_half, procedural, none"):
        ObjectSetConfig(mix="ycb")
    with pytest.raises(ValueError, match=r"no objects \(mix=none and names is empty\)"):
        ObjectSetConfig(mix="none")
    with pytest.raises(ValueError, match="vertical_prob must be in"):
        ObjectSetConfig(vertical_prob=1.5)


@needs_scans
def test_half_mix_trains_on_13_scans_and_holds_out_the_rest():
    """mix=paper_half: the paper's groups with the 13 training scans as one group; the held-out
    13 are the others, each of the 26 in exactly one half, table 1's four scans in training;
    every kind of item (bowl, cup, box, bottle, fruit) is in both halves."""
    train, held = set(ob.SCANNED_TRAIN), set(ob.SCANNED_HELDOUT)
    assert len(train) == len(held) == 13 and not train & held and train | held == set(ob.SCAN_FILES)
    assert {ob.SCANNED_OBJECTS[n] for n in ("apple", "sugar", "conditioner", "shampoo")} <= train
    for word in ("bowl", "cup", "box", "plastic_"):
        assert any(word in n for n in train) and any(word in n for n in held), word
    bank = ObjectBank(ObjectSetConfig(mix="paper_half", variants=1, num_points=50), "cpu")
    assert bank.group_labels == ["cuboid", "sphere", "cylinder", "scanned_train", "box", "basket"]
    scans = {n for n, g in zip(bank.names, bank.geometries) if g.kind == "scan"}
    assert scans == train
    # the scans share one group's quarter of the graspable draws, as in the paper mix
    m = 100_000
    u = (torch.arange(m, dtype=torch.float64) + 0.5) / m
    drawn = bank.sample_from(torch.zeros(m, dtype=torch.bool), u.float())
    is_scan = torch.tensor([g.kind == "scan" for g in bank.geometries])
    assert float(is_scan[drawn].float().mean()) == pytest.approx(0.25, abs=1e-3)
    labels, _ = single_object_entries(["scanned_heldout"])
    assert labels == list(ob.SCANNED_HELDOUT) and not set(labels) & scans


def test_single_object_entries_for_evaluation(tmp_path):
    folder = tmp_path / "f"
    _write_box(folder / "x.obj", (0.1, 0.1, 0.1))
    _write_box(folder / "y.ply", (0.1, 0.2, 0.1))
    labels, specs = single_object_entries(["cuboid", "apple", str(folder), {"path": str(folder / "x.obj"),
                                                                            "scale": 0.5, "name": "half"}])
    assert labels == ["cuboid", "apple", "x", "y", "half"]
    assert specs[:2] == ["cuboid", "apple"] and specs[2]["path"] == str(folder / "x.obj")
    assert specs[4] == {"path": str(folder / "x.obj"), "scale": 0.5, "container": False, "name": "half"}
    labels, _ = single_object_entries(["scanned"])
    assert labels == list(ob.SCAN_FILES)
    with pytest.raises(ValueError, match="two objects are labelled 'x'"):
        single_object_entries([str(folder), str(folder / "x.obj")])
    # the bank of those entries holds column i at index i
    labels, specs = single_object_entries(["sphere", str(folder), "box"])
    bank = ObjectBank(ObjectSetConfig(mix="none", names=specs, variants=1, num_points=50), "cpu")
    assert bank.names[:len(labels)] == labels


def test_random_up_axis_keeps_the_earlier_placement():
    """random_up_axis (checkpoints made before the reference's rule): graspables on a uniformly
    drawn face, containers upright, no standing copies."""
    bank = ObjectBank(ObjectSetConfig(mix="procedural", variants=1, random_up_axis=True), "cpu")
    assert not bank.is_vertical.any() and len(bank) == 5
    obj = torch.tensor([0, 0, 0, 4, 4])
    up = bank.up_axis_from(obj, torch.tensor([0.1, 0.5, 0.9, 0.1, 0.5]))
    assert up.tolist() == [0, 1, 2, 2, 2]


# ---------------------------------------------------------------------------- in the env
@pytest.mark.parametrize("container", ["true", "auto"])
def test_users_container_mesh_gives_release_tasks(tmp_path, container):
    """A user's cup, in millimetres, declared (or detected) a container on the Hydra command line:
    every release episode targets it and its task is tau_release; grasp episodes take the other
    mesh."""
    from siglona.envs.pipeline import make_siglona_env

    cup = _write_cup(tmp_path / "cup_mm.obj", scale=0.001)
    brick = _write_box(tmp_path / "brick.stl", (0.05, 0.2, 0.05))
    names = f"task.objects.names=[{{path:{cup},scale:0.001,container:{container}}},{brick}]"
    cfg = _compose("env.num_envs=16", "task.base=ideal", "task.objects.mix=none", names,
                   "task.spawn.release_prob=0.5", "task.stagger_start=false")
    env = make_siglona_env(cfg, "cpu")
    base = env.base_env
    assert base.bank.names == ["cup_mm", "brick"] and base.bank.is_container.tolist() == [True, False]
    np.testing.assert_allclose(base.bank.extents[0].numpy(), [0.09, 0.09, 0.1], atol=1e-6)
    td = env.reset()
    obj, task = base.obj_idx, base.task
    assert (obj == 0).any() and (obj == 1).any()
    assert (task[obj == 0] == TASK_RELEASE).all() and (task[obj == 1] == TASK_LONG).all()
    assert torch.equal(td["task_type"], task)
    # the cup stands upright: its opening up, its bottom on the floor
    assert torch.allclose(base.obj_rot[obj == 0][:, 2, 2], torch.ones(1))
    assert torch.allclose(base.obj_pos[obj == 0][:, 2], torch.full((1,), 0.05), atol=1e-6)


def test_env_task_type_follows_the_resting_pose(tmp_path):
    """With random_up_axis a brick rests on any face: the env's task is long exactly where the
    brick's long side lies flat in the resting rotation it placed (float64 reference)."""
    from siglona.envs.pipeline import make_siglona_env

    brick = _write_box(tmp_path / "brick.stl", (0.05, 0.2, 0.06))
    cfg = _compose("env.num_envs=48", "task.base=ideal", "task.objects.mix=none", f"task.objects.names=[{brick}]",
                   "task.objects.random_up_axis=true", "task.spawn.release_prob=0", "task.stagger_start=false")
    env = make_siglona_env(cfg, "cpu")
    env.set_seed(3)
    td = env.reset()
    base = env.base_env
    rots = base.obj_rot.double().numpy()
    expect = [reference_task((0.05, 0.2, 0.06), False, r) for r in rots]
    assert base.task.tolist() == expect and td["task_type"].tolist() == expect
    assert TASK_LONG in expect and TASK_SHORT in expect  # both poses drawn


def test_a_scans_generic_file_name_is_labelled_by_its_folder(tmp_path):
    box = trimesh.creation.box(extents=(0.1, 0.05, 0.04))
    (tmp_path / "mug").mkdir()
    box.export(tmp_path / "mug" / "visual.ply")
    box.export(tmp_path / "tray.stl")
    labels, _ = single_object_entries([str(tmp_path / "mug" / "visual.ply"), str(tmp_path / "tray.stl"),
                                       {"path": str(tmp_path / "mug" / "visual.ply"), "name": "cup"}])
    assert labels == ["mug", "tray", "cup"]
