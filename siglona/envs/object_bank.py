"""The objects of an experiment as device tensors: surface clouds, extents, containers.

Built once from :mod:`siglona.envs.objects` (procedural shapes at the facts-sheet dimensions, the
scanned items of paper table 1, or any mesh file), then indexed per environment.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .task import task_type as _task_type


@dataclass
class ObjectSetConfig:
    # registry names (siglona.envs.objects.object_names()) and/or paths of mesh files
    names: list = field(default_factory=lambda: ["cuboid", "sphere", "cylinder", "box", "basket"])
    variants: int = 32          # random draws of each procedural shape
    num_points: int = 1000
    objects_dir: str | None = None  # folder of the scanned items; default $SIGLONA_OBJECTS
    random_up_axis: bool = True  # non-containers rest on a random face
    seed: int = 0

    def __post_init__(self):
        if not self.names:
            raise ValueError("task.objects.names is empty")
        if self.variants <= 0 or self.num_points <= 0:
            raise ValueError("task.objects.variants and task.objects.num_points must be positive")


def _build_geometries(cfg: ObjectSetConfig):
    from pathlib import Path

    from siglona.envs import objects as O

    rng = np.random.default_rng(cfg.seed)
    out = []
    for name in cfg.names:
        if name in O.SCANNED_OBJECTS:
            out.append(O.make_object(name, objects_dir=cfg.objects_dir, num_points=cfg.num_points,
                                     seed=cfg.seed))
        elif name in O.object_names():
            for _ in range(cfg.variants):
                out.append(O.make_object(name, rng=rng, num_points=cfg.num_points))
        elif Path(name).suffix:
            out.append(O.load_mesh(name, num_points=cfg.num_points, seed=cfg.seed))
        else:
            raise KeyError(f"task.objects.names: {name!r} is neither a known object "
                           f"({', '.join(O.object_names())}) nor a mesh file")
    return out


# Proper rotations that turn object axis k into the world's up axis (cyclic permutations).
_UP = {
    0: ((0, 1, 0), (0, 0, 1), (1, 0, 0)),
    1: ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    2: ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
}


class ObjectBank:
    """All objects of an experiment: ``points`` / ``normals`` [K, P, 3], ``extents`` [K, 3],
    ``is_container`` [K] and their ``names``."""

    def __init__(self, cfg: ObjectSetConfig, device):
        self.cfg = cfg
        self.device = torch.device(device)
        geoms = _build_geometries(cfg)
        self.names = [g.name for g in geoms]
        self.geometries = geoms
        dev = self.device
        self.points = torch.stack([torch.as_tensor(g.points) for g in geoms]).float().to(dev)
        self.normals = torch.stack([torch.as_tensor(g.normals) for g in geoms]).float().to(dev)
        self.extents = torch.stack([torch.as_tensor(g.extents) for g in geoms]).float().to(dev)
        self.is_container = torch.tensor([bool(g.is_container) for g in geoms], device=dev)
        self.num_points = int(self.points.shape[1])
        self.up_rot = torch.tensor([_UP[k] for k in range(3)], dtype=torch.float32, device=dev)
        cont = torch.nonzero(self.is_container).flatten()
        grasp = torch.nonzero(~self.is_container).flatten()
        # An empty group falls back to the other so that any object set works.
        self.containers = cont if len(cont) else grasp
        self.graspables = grasp if len(grasp) else cont

    def __len__(self) -> int:
        return len(self.names)

    def sample(self, release: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Object index per env: a container where ``release`` is True, a graspable elsewhere."""
        return self.sample_from(release, torch.rand(release.shape[0], device=self.device, generator=gen))

    def sample_from(self, release: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sample`` from its uniform draw ``u`` [N]."""
        c = self.containers[(u * len(self.containers)).long().clamp(max=len(self.containers) - 1)]
        g = self.graspables[(u * len(self.graspables)).long().clamp(max=len(self.graspables) - 1)]
        return torch.where(release, c, g)

    def sample_up_axis(self, obj: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        """Which object axis points up: random for graspables (if enabled), z for containers."""
        return self.up_axis_from(obj, torch.rand(obj.shape[0], device=self.device, generator=gen))

    def up_axis_from(self, obj: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``sample_up_axis`` from its uniform draw ``u`` [N]."""
        up = (u * 3).long().clamp(max=2)
        if not self.cfg.random_up_axis:
            up = torch.full_like(up, 2)
        return torch.where(self.is_container[obj], torch.full_like(up, 2), up)

    def resting_rotation(self, obj: torch.Tensor, up: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        """Object -> world rotation Rz(yaw) @ P_up [N, 3, 3]."""
        c, s = torch.cos(yaw), torch.sin(yaw)
        zero, one = torch.zeros_like(c), torch.ones_like(c)
        rz = torch.stack([c, -s, zero, s, c, zero, zero, zero, one], -1).view(-1, 3, 3)
        return rz @ self.up_rot[up]

    def resting_height(self, obj: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
        """Centre height that puts the bounding box on the floor."""
        return 0.5 * (rot[:, 2, :].abs() * self.extents[obj]).sum(-1)

    def task_type(self, obj: torch.Tensor, aperture: float) -> torch.Tensor:
        return _task_type(self.extents[obj], self.is_container[obj], aperture)
