"""The onboard perception path of the paper's deployment, as a library (no ROS).

* :func:`backproject`: a segmentation mask + a depth image + pinhole intrinsics -> the object's
  points in the camera frame (OpenCV axes).
* :func:`sigma_points_from_depth`: the same PCA as :class:`~siglona.transforms.SigmaPointTransform`
  on those points with *uniform* weights: a depth camera samples the surface with a density that
  already falls with the solid angle, which the simulator's explicit weights emulate.
* :class:`OnboardRunner`: a step API that takes 5 Hz detections (mask + depth, or Sigma Points),
  odometry poses at any rate and 50 Hz proprioception, and returns 50 Hz commands through
  :class:`~siglona.transforms.KFUpsample`, :class:`~siglona.transforms.HistoryStack` and an exported
  policy (:func:`siglona.modules.export_actor`).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict

from siglona.transforms import HistoryStack, KFUpsample, PinholeIntrinsics, weighted_sigma_points


def backproject(depth: torch.Tensor, mask: torch.Tensor, intrinsics: PinholeIntrinsics):
    """Camera-frame points of the masked pixels.

    Args:
        depth: ``[*B, H, W]`` z-depth in metres (0 or non-finite: no return).
        mask: ``[*B, H, W]`` bool, the target's pixels.
        intrinsics: fx, fy, cx, cy (pixel centres at integer coordinates, OpenCV).

    Returns:
        ``(points [*B, H*W, 3], valid [*B, H*W] bool)``: every pixel's point, and which belong to
        the target and have a depth.
    """
    K = intrinsics
    h, w = depth.shape[-2:]
    v, u = torch.meshgrid(torch.arange(h, device=depth.device, dtype=depth.dtype),
                          torch.arange(w, device=depth.device, dtype=depth.dtype), indexing="ij")
    z = torch.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0)
    x = (u - K.cx) / K.fx * z
    y = (v - K.cy) / K.fy * z
    pts = torch.stack([x, y, z], -1).flatten(-3, -2)
    valid = (mask & (z > 0)).flatten(-2)
    return pts, valid


def sigma_points_from_depth(depth, mask, intrinsics: PinholeIntrinsics, alpha: float = 1.25,
                            min_visible: int = 10):
    """Sigma Points ``[*B, 7, 3]`` and validity of the target in a depth image (uniform weights)."""
    pts, valid = backproject(depth, mask, intrinsics)
    return weighted_sigma_points(pts, valid.to(pts.dtype), valid.sum(-1), alpha, min_visible)


class OnboardRunner:
    """50 Hz commands from asynchronous detections, odometry and proprioception.

    Args:
        policy: a deterministic module ``(proprio, sigma_short, sigma_long) -> action`` (e.g.
            :func:`siglona.modules.export_actor` of a SigLoMa actor).
        intrinsics: the camera's pinhole model.
        control_dt: the control period (0.02 s).
        max_delay: the oldest detection, in control steps, the filter can still use.
        alpha: the Sigma Point spread.
        action_clip: the command clip of paper table 6 (applied to the policy output).

    Call :meth:`odometry` whenever a camera pose arrives, :meth:`detection` (or
    :meth:`detection_sigma`) when a detection arrives, and :meth:`step` once per control period.
    A detection carries the time its image was taken; the filter corrects the state of that time
    and re-predicts to now through the stored ego-motion.
    """

    def __init__(self, policy, intrinsics: PinholeIntrinsics, control_dt: float = 0.02, max_delay: int = 10,
                 alpha: float = 1.25, history: dict | None = None,
                 action_clip=(0.5, 0.5, 0.5, math.pi / 6), device="cpu"):
        self.policy = policy
        self.K = intrinsics
        self.dt = float(control_dt)
        self.alpha = float(alpha)
        self.device = torch.device(device)
        self.kf = KFUpsample(in_keys=("sigma_meas", "sigma_meas_valid", "sigma_meas_age", "T_world_cam"),
                             dt=self.dt, max_delay=max_delay, intrinsics=intrinsics)
        self.history = HistoryStack(**(history or {}))
        self.clip = torch.tensor(action_clip, dtype=torch.float32, device=self.device)
        self.max_delay = int(max_delay)
        self.T_world_cam = torch.eye(4, device=self.device)
        self.pending = None  # (sigma [7, 3], valid, capture time)
        self.time = None
        self.last_action = torch.zeros(4, device=self.device)

    def odometry(self, T_world_cam: torch.Tensor, stamp: float | None = None):
        """The latest camera pose (4 x 4, camera to world) from visual odometry."""
        self.T_world_cam = torch.as_tensor(T_world_cam, dtype=torch.float32, device=self.device)

    def detection(self, mask: torch.Tensor, depth: torch.Tensor, stamp: float):
        """A segmentation mask and depth image taken at time ``stamp``."""
        sigma, valid = sigma_points_from_depth(torch.as_tensor(depth, dtype=torch.float32, device=self.device),
                                               torch.as_tensor(mask, device=self.device), self.K, self.alpha)
        self.detection_sigma(sigma, valid, stamp)

    def detection_sigma(self, sigma: torch.Tensor, valid, stamp: float):
        """Sigma Points [7, 3] (camera frame at ``stamp``) from any detector."""
        self.pending = (torch.as_tensor(sigma, dtype=torch.float32, device=self.device),
                        torch.as_tensor(valid, dtype=torch.bool, device=self.device), float(stamp))

    @torch.no_grad()
    def step(self, proprio: torch.Tensor, stamp: float) -> torch.Tensor:
        """One control step at time ``stamp`` with proprioception [16] (projected gravity, base
        linear and angular velocity, previous action, task one-hot); returns the clipped
        command [v_x, v_y, w_z, pitch]. The previous-action slot is filled by the runner."""
        if self.pending is not None:
            sigma, valid, cap = self.pending
            age = int(round((stamp - cap) / self.dt))
            valid = valid & (0 <= age <= self.max_delay)
            self.pending = None
        else:
            sigma, valid, age = torch.zeros(7, 3, device=self.device), torch.tensor(False, device=self.device), 0
        td = TensorDict({
            "sigma_meas": sigma.unsqueeze(0), "sigma_meas_valid": torch.as_tensor(valid).view(1),
            "sigma_meas_age": torch.tensor([max(0, min(age, self.max_delay))], device=self.device),
            "T_world_cam": self.T_world_cam.unsqueeze(0),
        }, batch_size=[1], device=self.device)
        td = self.history(self.kf(td))
        prop = torch.as_tensor(proprio, dtype=torch.float32, device=self.device).clone()
        prop[9:13] = self.last_action
        action = self.policy(prop.unsqueeze(0), td["sigma_short"], td["sigma_long"])[0]
        self.last_action = action.clone()
        self.time = stamp
        return torch.maximum(torch.minimum(action, self.clip), -self.clip)
