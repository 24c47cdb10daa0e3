"""Perception transforms of siglona: point cloud -> Sigma Points -> memory / filter -> histories.

Every transform is a :class:`torchrl.envs.transforms.Transform` that works on any TorchRL env
writing the keys it reads (no dependency on :mod:`siglona.envs`). Typical training chain::

    SigmaPointTransform -> SigmaPointNoise -> BlindSpotDrift -> HistoryStack

and evaluation with the deployment timing::

    SigmaPointTransform -> LowRateMeasurement -> KFUpsample -> HistoryStack
"""

from siglona.transforms.geometry import PinholeIntrinsics, relative_pose, symmetric_eig3
from siglona.transforms.blind_spot import BlindSpotDrift
from siglona.transforms.history import HistoryStack
from siglona.transforms.kalman import KFUpsample
from siglona.transforms.noise import LowRateMeasurement, SigmaPointNoise
from siglona.transforms.sigma_points import (
    NUM_SIGMA_POINTS,
    SigmaPointTransform,
    compute_sigma_points,
    sigma_points_uvd,
    visibility_weights,
    weighted_sigma_points,
)

__all__ = [
    "BlindSpotDrift",
    "HistoryStack",
    "KFUpsample",
    "LowRateMeasurement",
    "NUM_SIGMA_POINTS",
    "PinholeIntrinsics",
    "SigmaPointNoise",
    "SigmaPointTransform",
    "compute_sigma_points",
    "relative_pose",
    "sigma_points_uvd",
    "visibility_weights",
    "weighted_sigma_points",
    "symmetric_eig3",
]
