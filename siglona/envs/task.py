"""Task geometry of SigLoMa: task types, optimal and hint poses, pose errors, success and failure.

All functions are batched over environments and pure (tensors in, tensors out).

Frames and conventions (world z-up):

* An object rests on the floor with centre ``c`` [N, 3] and rotation ``R_obj`` [N, 3, 3]
  (object frame -> world); ``extents`` [N, 3] are its bounding-box side lengths in its own frame.
* The end-effector (EE) is the gripper centre, rigidly fixed to the base at ``gripper_center``
  (0.41, 0, -0.07) m; its pose is (position, base yaw, base pitch); positive pitch is nose down.
* The approach direction ``u`` is a horizontal unit vector pointing from the robot's side towards
  the object. ``tau_short`` (no lying long side across the aperture, see :func:`task_type`) and
  ``tau_release`` approach along the line from the robot's start to the object; ``tau_long``
  approaches orthogonally to its (lying) long axis, from the side facing the robot's start.
* The optimal EE position stands ``offset`` (0.05 short, 0.07 long, 0.10 release, facts sheet)
  outside the object's support along ``u``: p* = c - (h_u + offset) u, with h_u the half-width of
  the object's box along u. Its height is the object centre's for grasps and ``release_height``
  above the container's rim for release. The optimal pitch reaches that height from the nominal
  base height (clipped to the pitch command range); release is level. The hint pose lies
  ``hint_distance`` (0.4 m) back along ``-u`` with the same orientation.
* Errors are expressed in the target frame (x along u, y lateral, z up): e_pos^2 = dp^T W_p dp,
  e_rot^2 = dTheta^T W_r dTheta with dTheta = (roll, pitch, yaw) errors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

TASK_SHORT, TASK_LONG, TASK_RELEASE = 0, 1, 2
TASK_NAMES = ("short", "long", "release")


@dataclass
class TaskGeometryConfig:
    # the ranges of its numbers, checked by siglona.config.from_dict with the key's full path
    RANGES = {"aperture": "> 0", "offset_short": ">= 0", "offset_long": ">= 0", "offset_release": ">= 0",
              "hint_distance": ">= 0", "nominal_base_height": "> 0",
              "pitch_limit": "(0, 1.5707963267948966]", "w_pos": ">= 0", "w_rot": ">= 0",
              "success_bounds": "> 0", "failure_bounds": "> 0"}

    aperture: float = 0.12
    offset_short: float = 0.05
    offset_long: float = 0.07
    offset_release: float = 0.10
    release_height: float = 0.05
    hint_distance: float = 0.4
    nominal_base_height: float = 0.28
    gripper_center: tuple[float, float, float] = (0.41, 0.0, -0.07)
    pitch_limit: float = math.pi / 6
    w_pos: tuple[float, float, float] = (2.0, 1.0, 0.1)
    w_rot: tuple[float, float, float] = (0.0, 0.5, 1.0)  # roll, pitch, yaw
    success_bounds: tuple[float, float, float, float] = (0.05, 0.03, 0.10, 0.15)  # dx, dy, dyaw, dpitch
    failure_bounds: tuple[float, float, float, float] = (0.10, 0.10, 0.20, 0.20)

    def __post_init__(self):
        for name in ("aperture", "hint_distance", "nominal_base_height", "pitch_limit"):
            if getattr(self, name) <= 0:
                raise ValueError(f"task.geometry.{name} must be positive, got {getattr(self, name)}")
        if any(b <= 0 for b in self.success_bounds + self.failure_bounds):
            raise ValueError("task.geometry success / failure bounds must be positive")


#: Second-longest / longest extent above which an object counts as isotropic ("round-ish"):
#: no long axis to approach across, so never tau_long (the reference's rule).
ISOTROPY_RATIO = 0.6


def task_type(extents: torch.Tensor, is_container: torch.Tensor, aperture: float,
              R_obj: torch.Tensor | None = None) -> torch.Tensor:
    """Task type per object (long [N]), the reference's rule: tau_release for containers;
    tau_long for an object that lies (its longest side horizontal), whose longest side exceeds
    ``aperture`` and that is not isotropic (second-longest / longest side <= :data:`ISOTROPY_RATIO`);
    tau_short otherwise. ``extents`` [N, 3] in the object's frame; ``R_obj`` [N, 3, 3] its resting
    rotation (object -> world; default: the object's own +z up). An upright bottle is a short-axis
    grasp: a vertical long axis gives no horizontal direction to approach across."""
    top2 = extents.topk(2, dim=-1).values
    longest, second = top2[:, 0], top2[:, 1]
    isotropic = second > ISOTROPY_RATIO * longest
    idx = extents.argmax(-1)
    if R_obj is None:
        up = (idx == 2).to(extents.dtype)
    else:  # world z component of the longest axis
        up = torch.gather(R_obj[:, 2, :], 1, idx.view(-1, 1)).squeeze(1)
    lying = up.abs() < 0.5  # the same test as approach_direction's ``flat``
    long = (longest > aperture) & ~isotropic & lying
    t = torch.where(long, TASK_LONG, TASK_SHORT)
    return torch.where(is_container, TASK_RELEASE, t).long()


def support_half_width(R_obj: torch.Tensor, extents: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Half-width of the object's box along world direction u: sum_i |u . a_i| e_i / 2."""
    proj = torch.einsum("nij,ni->nj", R_obj, u).abs()  # |u . a_j| for each object axis a_j
    return 0.5 * (proj * extents).sum(-1)


def approach_direction(c: torch.Tensor, R_obj: torch.Tensor, extents: torch.Tensor,
                       ttype: torch.Tensor, robot_xy: torch.Tensor) -> torch.Tensor:
    """Horizontal unit approach vector u [N, 3] (see the module docstring)."""
    to_obj = torch.zeros_like(c)
    to_obj[:, :2] = c[:, :2] - robot_xy
    to_obj = to_obj / to_obj.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    idx = extents.argmax(-1)
    axis = torch.gather(R_obj, 2, idx.view(-1, 1, 1).expand(-1, 3, 1)).squeeze(-1)  # long axis, world
    flat = axis[:, 2].abs() < 0.5
    perp = torch.stack([-axis[:, 1], axis[:, 0], torch.zeros_like(axis[:, 0])], -1)
    perp = perp / perp.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    sign = torch.where((perp * to_obj).sum(-1, keepdim=True) >= 0, 1.0, -1.0)
    perp = perp * sign
    use_perp = (ttype == TASK_LONG) & flat
    return torch.where(use_perp.unsqueeze(-1), perp, to_obj)


def pitch_for_height(z_target: torch.Tensor, cfg: TaskGeometryConfig) -> torch.Tensor:
    """Base pitch that puts the EE at height z_target from the nominal base height:
    z_b - r sin(theta + phi) = z with r, phi the polar form of the gripper offset (x, -z)."""
    gx, _, gz = cfg.gripper_center
    r = math.hypot(gx, gz)
    phi = math.atan2(-gz, gx)
    s = ((cfg.nominal_base_height - z_target) / r).clamp(-1.0, 1.0)
    return (torch.asin(s) - phi).clamp(-cfg.pitch_limit, cfg.pitch_limit)


@dataclass
class Targets:
    """Per-env optimal and hint poses."""

    p_opt: torch.Tensor   # [N, 3]
    p_hint: torch.Tensor  # [N, 3]
    yaw: torch.Tensor     # [N]
    pitch: torch.Tensor   # [N]
    u: torch.Tensor       # [N, 3]


def optimal_pose(c, R_obj, extents, ttype, robot_xy, cfg: TaskGeometryConfig) -> Targets:
    """Optimal and hint EE poses for each env (see the module docstring)."""
    u = approach_direction(c, R_obj, extents, ttype, robot_xy)
    # Python scalars, not a device tensor built per call (that would be a host-to-device copy)
    offset = torch.where(ttype == TASK_SHORT, cfg.offset_short,
                         torch.where(ttype == TASK_LONG, cfg.offset_long, cfg.offset_release)).to(c.dtype)
    h = support_half_width(R_obj, extents, u)
    p = c - (h + offset).unsqueeze(-1) * u
    top = c[:, 2] + 0.5 * (R_obj[:, 2, :].abs() * extents).sum(-1)
    release = ttype == TASK_RELEASE
    p[:, 2] = torch.where(release, top + cfg.release_height, c[:, 2])
    pitch = torch.where(release, torch.zeros_like(p[:, 2]), pitch_for_height(p[:, 2], cfg))
    yaw = torch.atan2(u[:, 1], u[:, 0])
    return Targets(p_opt=p, p_hint=p - cfg.hint_distance * u, yaw=yaw, pitch=pitch, u=u)


def wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def pose_errors(ee_pos, yaw, pitch, roll, tgt: Targets) -> dict[str, torch.Tensor]:
    """EE errors in the target frame: dp [N, 3] (x along u, y lateral, z), droll, dpitch, dyaw."""
    d = ee_pos - tgt.p_opt
    c, s = torch.cos(tgt.yaw), torch.sin(tgt.yaw)
    dp = torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], -1)
    return {"dp": dp, "droll": roll, "dpitch": pitch - tgt.pitch, "dyaw": wrap(yaw - tgt.yaw)}


def weighted_errors(err: dict, cfg: TaskGeometryConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """(e_pos, e_rot): square roots of the weighted quadratic forms of the facts sheet."""
    dp2 = err["dp"].square()
    e_pos2 = sum(w * dp2[:, i] for i, w in enumerate(cfg.w_pos))
    e_rot2 = sum(w * err[k].square() for w, k in zip(cfg.w_rot, ("droll", "dpitch", "dyaw")))
    return e_pos2.sqrt(), e_rot2.sqrt()


def within_bounds(err: dict, bounds) -> torch.Tensor:
    bx, by, byaw, bpitch = bounds
    return ((err["dp"][:, 0].abs() < bx) & (err["dp"][:, 1].abs() < by)
            & (err["dyaw"].abs() < byaw) & (err["dpitch"].abs() < bpitch))


def is_success(err: dict, cfg: TaskGeometryConfig) -> torch.Tensor:
    """Inside the success bounds: |dx| < 0.05, |dy| < 0.03 m, |dyaw| < 0.10, |dpitch| < 0.15 rad."""
    return within_bounds(err, cfg.success_bounds)


def is_failure(err: dict, cfg: TaskGeometryConfig) -> torch.Tensor:
    """Outside the failure bounds (judged at timeout): any |error| >= its bound."""
    bx, by, byaw, bpitch = cfg.failure_bounds
    return ((err["dp"][:, 0].abs() >= bx) | (err["dp"][:, 1].abs() >= by)
            | (err["dyaw"].abs() >= byaw) | (err["dpitch"].abs() >= bpitch))


def path_distance(ee_pos: torch.Tensor, tgt: Targets) -> torch.Tensor:
    """Horizontal distance from the EE to the segment hint -> optimal (d_path)."""
    a, b, p = tgt.p_hint[:, :2], tgt.p_opt[:, :2], ee_pos[:, :2]
    ab = b - a
    t = ((p - a) * ab).sum(-1) / ab.square().sum(-1).clamp_min(1e-9)
    closest = a + t.clamp(0.0, 1.0).unsqueeze(-1) * ab
    return (p - closest).norm(dim=-1)
