"""KFUpsample against a plain float64 NumPy Kalman filter; delayed measurements; resets."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from _dummy_env import DummyPointCloudEnv, no_host_sync, requires_cuda
from siglona.transforms import HistoryStack, KFUpsample, LowRateMeasurement, SigmaPointTransform

FX, FY = 227.38, 227.25
DT = 0.02


class NumpyKF:
    """Textbook filter, one loop per env and point, written from FACTS.md (not from the torch code)."""

    def __init__(self, B, M=7, su=20.0, sv=20.0, sz=0.05, q=(1e-6, 1e-5), p0=(1e-2, 1e-1)):
        self.x = np.zeros((B, M, 6))
        self.P = np.zeros((B, M, 6, 6))
        self.init = np.zeros(B, bool)
        self.su, self.sv, self.sz = su, sv, sz
        self.Q = np.diag([q[0]] * 3 + [q[1]] * 3)
        self.P0 = np.diag([p0[0]] * 3 + [p0[1]] * 3)

    def predict(self, rel):
        F = np.block([[np.eye(3), DT * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
        for b in range(self.x.shape[0]):
            R, t = rel[b, :3, :3], rel[b, :3, 3]
            G = np.block([[R, np.zeros((3, 3))], [np.zeros((3, 3)), R]])
            for m in range(self.x.shape[1]):
                s, v = self.x[b, m, :3], self.x[b, m, 3:]
                s_minus = s + v * DT  # constant velocity in C_{t-1}
                self.x[b, m, :3] = R @ s_minus + t  # into C_t
                self.x[b, m, 3:] = R @ v
                self.P[b, m] = G @ F @ self.P[b, m] @ F.T @ G.T + self.Q

    def update(self, b, z):
        if not self.init[b]:
            self.x[b, :, :3], self.x[b, :, 3:] = z, 0.0
            self.P[b] = self.P0
            self.init[b] = True
            return
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        for m in range(self.x.shape[1]):
            Z = z[m, 2]
            Rm = np.diag([(Z / FX * self.su) ** 2, (Z / FY * self.sv) ** 2, self.sz**2])
            S = H @ self.P[b, m] @ H.T + Rm
            K = self.P[b, m] @ H.T @ np.linalg.inv(S)
            self.x[b, m] = self.x[b, m] + K @ (z[m] - H @ self.x[b, m])
            self.P[b, m] = (np.eye(6) - K @ H) @ self.P[b, m]

    def outputs(self):
        pts = np.where(self.init[:, None, None], self.x[..., :3], 0.0)
        cov = np.where(self.init[:, None, None, None], self.P[..., :3, :3], 0.0)
        return pts, cov


def rot(rv):
    th = np.linalg.norm(rv)
    if th < 1e-12:
        return np.eye(3)
    k = rv / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx


def scenario(rng, steps, B, p_meas=0.3):
    """Moving camera, slowly moving object; measurements in the camera frame of their step."""
    T = np.zeros((steps, B, 4, 4))
    T[..., 3, 3] = 1.0
    R = np.stack([rot(rng.normal(scale=0.5, size=3)) for _ in range(B)])
    c = rng.normal(size=(B, 3))
    obj = rng.normal(scale=0.1, size=(B, 7, 3)) + np.array([0.0, 0.0, 0.0])
    vel = rng.normal(scale=0.2, size=(B, 1, 3))
    z = np.zeros((steps, B, 7, 3))
    for s in range(steps):
        T[s, :, :3, :3], T[s, :, :3, 3] = R, c
        # object 1-2 m in front of the camera at the start, then it drifts in the world
        if s == 0:
            obj = obj + (c + np.einsum("bij,j->bi", R, [0.0, 0.0, 1.5]))[:, None, :]
        obj_s = obj + vel * DT * s
        pc = np.einsum("bji,bmj->bmi", R, obj_s - c[:, None, :])
        z[s] = pc + rng.normal(scale=0.01, size=pc.shape)
        R = np.stack([rot(rng.normal(scale=0.08, size=3)) for _ in range(B)]) @ R
        c = c + rng.normal(scale=0.03, size=(B, 3))
    valid = rng.random((steps, B)) < p_meas
    return T, z, valid


def td_of(z, valid, age, T):
    B = z.shape[0]
    return TensorDict(
        {"sigma_meas": torch.as_tensor(z, dtype=torch.float32),
         "sigma_meas_valid": torch.as_tensor(valid, dtype=torch.bool),
         "sigma_meas_age": torch.as_tensor(age, dtype=torch.long),
         "T_world_cam": torch.as_tensor(T, dtype=torch.float32)},
        [B],
    )


def run_kf(kf, z, valid, age, T, reset_after=None):
    """Steps the transform; ``reset_after[s] = mask`` resets envs after step s (same observation)."""
    outs = []
    B = z.shape[1]
    for s in range(z.shape[0]):
        td = td_of(z[s], valid[s], age[s], T[s])
        td = kf._reset(TensorDict({}, [B]), td) if s == 0 else kf(td)
        outs.append((td["sigma_points"].double().numpy(), td["sigma_cov"].double().numpy(),
                     td["sigma_kf_valid"].numpy().copy()))
        if reset_after is not None and s in reset_after:
            m = torch.as_tensor(reset_after[s])
            no_meas = td_of(z[s], np.zeros(B, bool), age[s], T[s])
            kf._reset(TensorDict({"_reset": m.unsqueeze(-1)}, [B]), no_meas)
    return outs


def test_matches_numpy_kalman_filter():
    rng = np.random.default_rng(0)
    steps, B = 40, 5
    T, z, valid = scenario(rng, steps, B)
    valid[0, 0] = True
    kf = KFUpsample(max_delay=3)
    outs = run_kf(kf, z, valid, np.zeros((steps, B), int), T)
    ref = NumpyKF(B)
    for s in range(steps):
        if s > 0:
            ref.predict(np.linalg.inv(T[s]) @ T[s - 1])
        for b in range(B):
            if valid[s, b]:
                ref.update(b, z[s, b])
        pts, cov = ref.outputs()
        np.testing.assert_allclose(outs[s][0], pts, atol=2e-4)
        np.testing.assert_allclose(outs[s][1], cov, rtol=2e-3, atol=1e-8)
        np.testing.assert_array_equal(outs[s][2], ref.init)
    # the filter really tracks: late estimates sit near the measurements
    assert np.abs(outs[-1][0] - z[-1]).max() < 0.1


def test_delayed_measurement_equals_undelayed_at_capture_time():
    rng = np.random.default_rng(1)
    D = 4
    B = D + 1  # env b receives its delayed measurements with age b
    steps = 20
    T, z, _ = scenario(rng, steps, B)
    age = np.zeros((steps, B), int)
    s1, s2, s3 = 2, 8, 9  # capture steps; s3 < s2 + k for k >= 2: fused into the rewritten history
    v_now = np.zeros((steps, B), bool)
    v_now[[s1, s2, s3]] = True
    z_del = np.zeros_like(z)
    v_del = np.zeros((steps, B), bool)
    v_del[s1] = True
    z_del[s1] = z[s1]
    for b in range(B):
        for s in (s2, s3):
            z_del[s + b, b] = z[s, b]  # captured at s, in the frame of step s, arrives b steps later
            v_del[s + b, b] = True
            age[s + b, b] = b
    ref = run_kf(KFUpsample(max_delay=D), z, v_now, np.zeros((steps, B), int), T)
    got = run_kf(KFUpsample(max_delay=D), z_del, v_del, age, T)
    for b in range(B):
        for s in range(s3 + b, steps):
            np.testing.assert_allclose(got[s][0][b], ref[s][0][b], atol=2e-5)
            np.testing.assert_allclose(got[s][1][b], ref[s][1][b], rtol=1e-4, atol=1e-10)
        # before the delayed measurement arrives, the estimate lacks it
        if b > 0:
            assert np.abs(got[s2][0][b] - ref[s2][0][b]).max() > 1e-4


def test_ignored_measurements_and_empty_filter():
    B = 3
    T = np.broadcast_to(np.eye(4), (6, B, 4, 4)).copy()
    z = np.ones((6, B, 7, 3))
    valid = np.zeros((6, B), bool)
    age = np.zeros((6, B), int)
    valid[2] = True
    age[2] = [3, 2, 6]  # env 0: before the reset; env 1: fine; env 2: beyond max_delay
    outs = run_kf(KFUpsample(max_delay=5), z, valid, age, T)
    for s in range(2):
        assert not outs[s][2].any() and (outs[s][0] == 0).all() and (outs[s][1] == 0).all()
    np.testing.assert_array_equal(outs[2][2], [False, True, False])
    np.testing.assert_allclose(outs[5][0][1], 1.0, atol=1e-6)
    assert (outs[5][0][[0, 2]] == 0).all()


def test_partial_reset_reinitialises_from_next_measurement_only():
    rng = np.random.default_rng(2)
    steps, B = 24, 3
    T, z, valid = scenario(rng, steps, B, p_meas=0.5)
    valid[0] = True
    valid[11:15, 1] = False
    valid[15, 1] = True
    age = np.zeros((steps, B), int)
    mask = np.array([False, True, False])
    ref = run_kf(KFUpsample(max_delay=2), z, valid, age, T)
    got = run_kf(KFUpsample(max_delay=2), z, valid, age, T, reset_after={10: mask})
    for s in range(steps):
        for i in (0, 2):
            np.testing.assert_array_equal(got[s][0][i], ref[s][0][i])
    for s in range(11, 15):
        assert not got[s][2][1] and (got[s][0][1] == 0).all()
    # re-initialised from the measurement at step 15: x = z, P = P0
    np.testing.assert_allclose(got[15][0][1], z[15, 1], atol=1e-6)
    np.testing.assert_allclose(got[15][1][1], np.broadcast_to(1e-2 * np.eye(3), (7, 3, 3)), atol=1e-9)
    assert np.abs(ref[15][0][1] - z[15, 1]).max() > 1e-6  # without the reset it would be a fused value


def test_pipeline_in_transformed_env():
    env = TransformedEnv(
        DummyPointCloudEnv(batch_size=(2, 3), episode_len=(8, 14), yaw_rate=0.1, seed=4),
        Compose(
            SigmaPointTransform(seed=1),
            LowRateMeasurement(period=3, latency=2, random_phase=True, seed=2),
            KFUpsample(max_delay=3),
            HistoryStack(short_len=3, long_len=2, long_stride=3),
        ),
    )
    check_env_specs(env)
    r = env.rollout(30, break_when_any_done=False)
    assert r["next", "done"].any()
    for key in ("sigma_points", "sigma_cov", "sigma_short", "sigma_long"):
        assert torch.isfinite(r[key]).all()
    ok = r["sigma_kf_valid"]
    assert ok.any() and (~ok).any()
    # where the filter is initialised its covariance is a proper (positive) covariance
    diag = torch.diagonal(r["sigma_cov"], dim1=-2, dim2=-1)
    assert (diag[ok] > 0).all() and (diag[~ok] == 0).all()
    # a delivered measurement pulls the estimate close to it (measurement noise is small)
    got = r["sigma_meas_valid"] & ok
    assert got.any()
    err = (r["sigma_points"] - r["sigma_meas"]).norm(dim=-1)[got]
    assert err.max() < 0.5


@requires_cuda
def test_cuda_matches_cpu_without_host_sync():
    rng = np.random.default_rng(8)
    D, steps = 3, 16
    B = D + 1
    T, z, valid = scenario(rng, steps, B, p_meas=0.4)
    age = np.tile(np.arange(B), (steps, 1))
    ref = run_kf(KFUpsample(max_delay=D), z, valid, age, T)
    kf = KFUpsample(max_delay=D)
    kf._reset(TensorDict({}, [B], device="cuda"), td_of(z[0], valid[0], age[0], T[0]).to("cuda"))
    outs = [None]
    # inputs are built before the no-sync block: a host-to-device copy of a list is itself a sync
    mask = torch.tensor([True, False, True, False], device="cuda")
    reset_in = TensorDict({"_reset": mask}, [B], device="cuda")
    reset_out = td_of(z[0], valid[0], age[0], T[0]).to("cuda")
    with no_host_sync():
        for s in range(1, steps):
            outs.append(kf(td_of(z[s], valid[s], age[s], T[s]).to("cuda"))["sigma_points"])
        kf._reset(reset_in, reset_out)
    for s in range(1, steps):
        np.testing.assert_allclose(outs[s].cpu().double().numpy(), ref[s][0], atol=5e-4)


def test_static_object_with_moving_camera_beats_raw_measurement_noise():
    """A static object seen by a moving camera: the KF error is well below the measurement noise."""
    B, steps, fx, fy = 64, 120, 227.38, 227.25
    g = torch.Generator().manual_seed(0)
    kf = KFUpsample(in_keys=("sigma_meas", "sigma_meas_valid", "T_world_cam"), dt=0.02)
    # 7 static points about 1 m in front of the start pose (camera frame = world frame at t = 0)
    p_w = torch.tensor([0.0, 0.05, 1.0]) + 0.05 * torch.randn(B, 7, 3, generator=g)
    kf_sq, raw_sq = [], []
    for t in range(steps):
        yaw = 0.2 * np.sin(0.05 * t)
        c, s = np.cos(yaw), np.sin(yaw)
        T = torch.eye(4).repeat(B, 1, 1)
        T[:, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float32)
        T[:, :3, 3] = torch.tensor([0.1 * np.sin(0.03 * t), 0.0, 0.002 * t])
        R, tr = T[:, :3, :3], T[:, :3, 3]
        p_c = torch.einsum("bji,bmj->bmi", R, p_w - tr.unsqueeze(1))  # R^T (p_w - t)
        z = p_c[..., 2:3]
        std = torch.cat([z / fx * 20.0, z / fy * 20.0, torch.full_like(z, 0.05)], -1)
        meas = p_c + std * torch.randn(p_c.shape, generator=g)
        td = kf(TensorDict({"sigma_meas": meas, "sigma_meas_valid": torch.ones(B, dtype=torch.bool),
                            "T_world_cam": T}, [B]))
        if t >= 40:
            kf_sq.append((td["sigma_points"] - p_c).square().sum(-1).mean())
            raw_sq.append((meas - p_c).square().sum(-1).mean())
    kf_rms, raw_rms = torch.stack(kf_sq).mean().sqrt(), torch.stack(raw_sq).mean().sqrt()
    print(f"KF RMS {kf_rms:.4f} m, raw {raw_rms:.4f} m")
    assert kf_rms < 0.5 * raw_rms, (kf_rms, raw_rms)
