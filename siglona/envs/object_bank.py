"""The objects of an experiment as device tensors: surface clouds, extents, containers, draws.

An object set is a *mix* (a named list of entries) plus the user's own entries, ``names``. An
entry is one of

* a registry name (:func:`siglona.envs.objects.object_names`): a procedural shape (``cuboid``,
  ``sphere``, ``cylinder``; ``box`` and ``basket`` are containers), a scanned item (its
  ``obj_set`` folder name, or ``apple`` / ``sugar``), ``scanned`` for all 26 scanned items, or
  ``scanned_train`` / ``scanned_heldout`` for the two halves of 13
  (:data:`siglona.envs.objects.SCANNED_TRAIN`);
* a mesh file (any suffix trimesh reads) or a folder, which stands for every ``.ply`` / ``.obj`` /
  ``.stl`` directly in it;
* a mapping ``{path: FILE_OR_FOLDER, scale: 0.001, container: true|false|auto, name: LABEL}``
  (only ``path`` is required): ``scale`` multiplies the vertices, ``container: true`` makes the
  mesh a release target (its opening at +z), ``auto`` decides by
  :func:`siglona.envs.objects.has_open_top`, and ``name`` labels it (default: the file's stem, or its folder's name for a
  ``visual.ply`` / ``collision.obj`` and the like).

On the Hydra command line: ``task.objects.names='[/data/mug.obj,{path:/data/mm,scale:0.001}]'``.

Mixes (:data:`MIXES`): ``paper`` (the paper's training distribution: cuboid, sphere, cylinder,
the 26 scanned items, box, basket), ``paper_half`` (the same with ``scanned_train`` for the
scans: evaluate on ``scanned_heldout`` for scans never seen in training), ``procedural`` (the
same without the scans) and ``none``.

Placement and task rules (the reference's): every object rests with its own +z up, at a random
yaw. Scans and the user's meshes keep the pose of their file; a cuboid or cylinder lies on its
side, and with probability ``vertical_prob`` (0.01) stands on end instead (those draws are
separate bank entries, :func:`siglona.envs.objects.stand_on_end`). The task type of an object is
:func:`siglona.envs.task.task_type` of its extents, container flag and resting pose: a
long-axis grasp only while its longest side lies flat (an upright scanned bottle is a short-axis
grasp, as a cylinder stood on end).

Draws (:meth:`ObjectBank.sample_from`): a release episode draws a container, any other a
graspable object. Every entry of the mix and of ``names`` is one *group* (``scanned`` and a
folder are one group each), and the groups that hold graspable objects share the graspable draws
equally, as the reference draws a shape type first; inside a group the draws are uniform, with
its standing primitives taking ``vertical_prob`` of the group's share. Containers likewise.

Bank order: the first object of each group comes first (index ``i`` is group ``i``'s object), then
the other objects of every group, then the standing primitives. An evaluation that gives one
single-object entry per column (:func:`single_object_entries`) finds column ``i`` at index ``i``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .task import task_type as _task_type

__all__ = ["ObjectSetConfig", "ObjectEntry", "ObjectBank", "MIXES", "parse_entries", "single_object_entries"]

#: Named mixes of entries (see the module docstring).
MIXES = {
    "paper": ("cuboid", "sphere", "cylinder", "scanned", "box", "basket"),
    # the paper's mix with half of the scans (objects.SCANNED_TRAIN): evaluate on scanned_heldout
    "paper_half": ("cuboid", "sphere", "cylinder", "scanned_train", "box", "basket"),
    "procedural": ("cuboid", "sphere", "cylinder", "box", "basket"),
    "none": (),
}
#: Procedural shapes that may stand on end (a sphere looks the same either way).
STANDING_KINDS = ("cuboid", "cylinder")
ENTRY_KEYS = ("path", "scale", "container", "name")


@dataclass
class ObjectSetConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"variants": ">= 1", "num_points": ">= 1", "vertical_prob": "[0, 1]"}

    # named mix of entries (MIXES: paper, paper_half, procedural, none); `names` are added to it
    mix: str = "paper"
    # the user's entries: registry names, mesh files, folders, {path:, scale:, container:, name:}
    names: list = field(default_factory=list)
    variants: int = 32          # random draws of each procedural shape
    num_points: int = 1000      # surface samples per object (as the reference)
    objects_dir: str | None = None  # folder of the scanned items (default: see siglona.envs.scans)
    vertical_prob: float = 0.01  # a cuboid / cylinder stands on end with this probability
    # true: every graspable object rests on a uniformly drawn face (any of its three axes up)
    # instead of the placement above (no standing entries); the rule of checkpoints made before
    # the reference's was adopted
    random_up_axis: bool = False
    seed: int = 0

    def __post_init__(self):
        if self.mix not in MIXES:
            raise ValueError(f"task.objects.mix must be one of {', '.join(MIXES)}, got {self.mix!r}")
        if self.names is None or isinstance(self.names, (str, dict)):
            raise ValueError(f"task.objects.names must be a list of entries, got {self.names!r}")
        self.names = list(self.names)
        if not MIXES[self.mix] and not self.names:
            raise ValueError("task.objects: no objects (mix=none and names is empty)")
        if self.variants <= 0 or self.num_points <= 0:
            raise ValueError("task.objects.variants and task.objects.num_points must be positive")
        if not 0.0 <= self.vertical_prob <= 1.0:
            raise ValueError(f"task.objects.vertical_prob must be in [0, 1], got {self.vertical_prob}")


# ---------------------------------------------------------------------------- entries
@dataclass(frozen=True)
class ObjectEntry:
    """One object to build: a registry name, or a mesh file with its scale and container flag."""

    label: str
    name: str | None = None   # registry name (procedural or scanned)
    path: str | None = None   # mesh file
    scale: float = 1.0
    container: bool | str = False  # True, False or "auto"

    @property
    def procedural(self) -> bool:
        from . import objects as O

        return self.name is not None and self.name not in O.SCANNED_OBJECTS

    def spec(self):
        """The entry as a config value (a registry name, or a mapping) that parses back to it."""
        if self.name is not None:
            return self.name
        return {"path": self.path, "scale": self.scale, "container": self.container, "name": self.label}


def _folder_files(folder: Path, where: str) -> list[Path]:
    from . import objects as O

    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in O.MESH_SUFFIXES)
    if not files:
        raise FileNotFoundError(f"{where}: the folder {folder} holds no {' / '.join(O.MESH_SUFFIXES)} file")
    return files


# file names that say nothing of the object (a scan's folder holds visual.ply and collision.obj):
# such a file is labelled by its folder
_GENERIC_STEMS = ("visual", "collision", "mesh", "model", "scan")


def _stem(path: Path) -> str:
    return path.parent.name if path.stem.lower() in _GENERIC_STEMS and path.parent.name else path.stem


def _path_entries(raw, where: str, scale=1.0, container=False, label=None) -> list[ObjectEntry]:
    p = Path(str(raw)).expanduser()
    if p.is_dir():
        return [ObjectEntry(_stem(f) if label is None else f"{label}/{_stem(f)}", path=str(f), scale=scale,
                            container=container) for f in _folder_files(p, where)]
    if p.is_file():
        return [ObjectEntry(_stem(p) if label is None else label, path=str(p), scale=scale, container=container)]
    raise FileNotFoundError(f"{where}: mesh file or folder {p} does not exist")


def _parse_one(item, where: str) -> list[ObjectEntry]:
    from . import objects as O

    if isinstance(item, dict):
        unknown = sorted(set(item) - set(ENTRY_KEYS))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {', '.join(map(str, unknown))} in {item!r}; "
                             f"an entry mapping takes {', '.join(ENTRY_KEYS)}")
        if not item.get("path"):
            raise ValueError(f"{where}: an entry mapping needs path: (a mesh file or a folder), got {item!r}")
        scale = item.get("scale", 1.0)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"{where}: scale must be a positive number, got {scale!r} in {item!r}")
        container = item.get("container", False)
        if container not in (True, False, "auto"):
            raise ValueError(f"{where}: container must be true, false or auto, got {container!r} in {item!r}")
        label = item.get("name")
        return _path_entries(item["path"], where, float(scale), container, None if label is None else str(label))
    if not isinstance(item, str) or not item:
        raise ValueError(f"{where}: an entry is a registry name, a path or a mapping, got {item!r}")
    if item in O.SCAN_GROUPS:
        return [ObjectEntry(n, name=n) for n in O.SCAN_GROUPS[item]]
    if item in O.object_names():
        return [ObjectEntry(item, name=item)]
    p = Path(item).expanduser()
    if p.exists() or p.suffix:
        return _path_entries(item, where)
    raise KeyError(f"{where}: {item!r} is neither a known object ({', '.join(O.object_names())}, "
                   f"{', '.join(O.SCAN_GROUPS)}) nor a mesh file or folder")


def parse_entries(items, where: str = "task.objects.names") -> list[list[ObjectEntry]]:
    """The groups of entries of a list of config entries (see the module docstring): one group per
    item, in order. One error naming ``where`` and the item for anything it cannot use."""
    return [_parse_one(item, f"{where}[{i}]") for i, item in enumerate(items)]


def single_object_entries(items, where: str = "eval.objects") -> tuple[list[str], list]:
    """``(labels, entries)``: ``items`` expanded so that each entry stands for exactly one object
    (``scanned`` into the 26 items, a folder into its files), for per-object evaluation. Labels
    are registry names or file stems (a mapping's ``name`` wins) and must be unique."""
    labels, specs = [], []
    for group in parse_entries(items, where):
        for e in group:
            labels.append(e.label)
            specs.append(e.spec())
    seen = set()
    for label in labels:
        if label in seen:
            raise ValueError(f"{where}: two objects are labelled {label!r}; label them apart with "
                             f"{{path: ..., name: ...}}")
        seen.add(label)
    return labels, specs


# ---------------------------------------------------------------------------- building
@dataclass
class _Built:
    geometry: object
    group: int
    vertical: bool = False


def _build(cfg: ObjectSetConfig) -> tuple[list[_Built], list[str]]:
    """Every object of ``cfg`` in bank order, and the group labels."""
    from . import objects as O

    raw = list(MIXES[cfg.mix]) + list(cfg.names)
    groups = parse_entries(list(MIXES[cfg.mix]), "task.objects.mix") + parse_entries(cfg.names)
    rng = np.random.default_rng(cfg.seed)
    per_group: list[list[_Built]] = []
    labels = []
    for gi, (item, entries) in enumerate(zip(raw, groups)):
        labels.append(item if isinstance(item, str) and item in O.SCAN_GROUPS else
                      entries[0].label if len(entries) == 1 else str(Path(entries[0].path).parent))
        built = []
        for e in entries:
            if e.procedural:
                built += [_Built(O.make_object(e.name, rng=rng, num_points=cfg.num_points), gi)
                          for _ in range(cfg.variants)]
            elif e.name is not None:
                built.append(_Built(O.make_object(e.name, objects_dir=cfg.objects_dir, num_points=cfg.num_points,
                                                  seed=cfg.seed), gi))
            else:
                g = O.load_mesh(e.path, e.scale, e.label, num_points=cfg.num_points, seed=cfg.seed)
                g.is_container = O.has_open_top(g.mesh) if e.container == "auto" else bool(e.container)
                built.append(_Built(g, gi))
        per_group.append(built)
    standing = []
    if not cfg.random_up_axis and cfg.vertical_prob > 0:
        standing = [_Built(O.stand_on_end(b.geometry), b.group, True)
                    for built in per_group for b in built
                    if b.geometry.kind in STANDING_KINDS and not b.geometry.is_container]
    ordered = [b[0] for b in per_group] + [x for b in per_group for x in b[1:]] + standing
    return ordered, labels


def _draw_weights(group: np.ndarray, vertical: np.ndarray, vertical_prob: float) -> np.ndarray:
    """Probability of each object of one role (graspable or container), see the module docstring."""
    w = np.zeros(len(group))
    ids = np.unique(group)
    for g in ids:
        lying = (group == g) & ~vertical
        stand = (group == g) & vertical
        share = 1.0 / len(ids)
        if stand.any():
            w[lying] = share * (1.0 - vertical_prob) / max(lying.sum(), 1)
            w[stand] = share * vertical_prob / stand.sum()
        else:
            w[lying] = share / lying.sum()
    return w / w.sum()


# Proper rotations that turn object axis k into the world's up axis (cyclic permutations).
_UP = {
    0: ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    1: ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    2: ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
}


class ObjectBank:
    """All objects of an experiment: ``points`` / ``normals`` [K, P, 3], ``extents`` [K, 3],
    ``is_container`` / ``is_vertical`` [K], ``group`` [K] (index into ``group_labels``) and their
    ``names``; ``container_cdf`` / ``graspable_cdf`` are the cumulative draw probabilities over
    ``containers`` / ``graspables`` (object indices)."""

    def __init__(self, cfg: ObjectSetConfig, device):
        self.cfg = cfg
        self.device = torch.device(device)
        built, self.group_labels = _build(cfg)
        geoms = [b.geometry for b in built]
        self.names = [g.name for g in geoms]
        self.geometries = geoms
        dev = self.device
        self.points = torch.from_numpy(np.stack([g.points for g in geoms])).float().to(dev)
        self.normals = torch.from_numpy(np.stack([g.normals for g in geoms])).float().to(dev)
        self.extents = torch.from_numpy(np.stack([g.extents for g in geoms])).float().to(dev)
        cont = np.array([bool(g.is_container) for g in geoms])
        vert = np.array([b.vertical for b in built])
        group = np.array([b.group for b in built])
        self.is_container = torch.from_numpy(cont).to(dev)
        self.is_vertical = torch.from_numpy(vert).to(dev)
        self.group = torch.from_numpy(group).to(dev)
        self.num_points = int(self.points.shape[1])
        self.up_rot = torch.tensor([_UP[k] for k in range(3)], dtype=torch.float32, device=dev)
        c_idx, g_idx = np.flatnonzero(cont), np.flatnonzero(~cont)
        # An empty role falls back to the other so that any object set works.
        c_idx, g_idx = (c_idx if len(c_idx) else g_idx), (g_idx if len(g_idx) else c_idx)
        self.containers = torch.from_numpy(c_idx).to(dev)
        self.graspables = torch.from_numpy(g_idx).to(dev)
        self.container_weights = _draw_weights(group[c_idx], vert[c_idx], cfg.vertical_prob)
        self.graspable_weights = _draw_weights(group[g_idx], vert[g_idx], cfg.vertical_prob)
        self.container_cdf = torch.from_numpy(np.cumsum(self.container_weights)).float().to(dev)
        self.graspable_cdf = torch.from_numpy(np.cumsum(self.graspable_weights)).float().to(dev)

    def __len__(self) -> int:
        return len(self.names)

    def sample(self, release: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Object index per env: a container where ``release`` is True, a graspable elsewhere."""
        return self.sample_from(release, torch.rand(release.shape[0], device=self.device, generator=gen))

    def sample_from(self, release: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sample`` from its uniform draw ``u`` [N]: the object whose cumulative draw probability
        first exceeds ``u`` (inverse-CDF, so one draw serves both roles)."""
        def pick(idx, cdf):
            k = torch.searchsorted(cdf, u.contiguous(), right=True).clamp(max=len(idx) - 1)
            return idx[k]

        return torch.where(release, pick(self.containers, self.container_cdf),
                           pick(self.graspables, self.graspable_cdf))

    def sample_up_axis(self, obj: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Which object axis points up: z, or (``random_up_axis``) random for graspables."""
        return self.up_axis_from(obj, torch.rand(obj.shape[0], device=self.device, generator=gen))

    def up_axis_from(self, obj: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sample_up_axis`` from its uniform draw ``u`` [N]."""
        z = torch.full_like(obj, 2)
        if not self.cfg.random_up_axis:
            return z
        up = (u * 3).long().clamp(max=2)
        return torch.where(self.is_container[obj], z, up)

    def resting_rotation(self, obj: torch.Tensor, up: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """Object -> world rotation Rz(yaw) @ P_up [N, 3, 3]."""
        c, s = torch.cos(yaw), torch.sin(yaw)
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).view(-1, 3, 3)
        return rz @ self.up_rot[up]

    def resting_height(self, obj: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """Centre height that puts the bounding box on the floor."""
        return 0.5 * (rot[:, 2, :].abs() * self.extents[obj]).sum(-1)

    def task_type(self, obj: torch.Tensor, aperture: float, rot: torch.Tensor | None = None) -> torch.Tensor:
        """:func:`siglona.envs.task.task_type` of the objects ``obj`` [N] resting with rotation
        ``rot`` [N, 3, 3] (default: their own +z up)."""
        return _task_type(self.extents[obj], self.is_container[obj], aperture, rot)
