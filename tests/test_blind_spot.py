"""BlindSpotDrift: ego-motion carry against NumPy, drift bounds and statistics, resets."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from _dummy_env import DummyPointCloudEnv, no_host_sync, requires_cuda
from siglona.transforms import BlindSpotDrift, SigmaPointTransform


def random_poses(rng, steps, batch):
    """Camera-to-world poses with sizeable rotations and translations, float64 ``[T, B, 4, 4]``."""
    out = np.zeros((steps, batch, 4, 4))
    for t in range(steps):
        for b in range(batch):
            rv = rng.normal(scale=0.4, size=3)
            th = np.linalg.norm(rv)
            k = rv / th
            Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            out[t, b, :3, :3] = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
            out[t, b, :3, 3] = rng.normal(scale=0.5, size=3)
            out[t, b, 3, 3] = 1.0
    return out


def obs(pts, valid, T):
    B = pts.shape[0]
    return TensorDict(
        {"sigma_points": torch.as_tensor(pts, dtype=torch.float32),
         "sigma_valid": torch.as_tensor(valid, dtype=torch.bool),
         "T_world_cam": torch.as_tensor(T, dtype=torch.float32)},
        [B],
    )


def np_carry(p_cam_then, T_then, T_now):
    """Points seen in camera frame ``then`` expressed in camera frame ``now`` (via the world)."""
    p_w = p_cam_then @ T_then[:3, :3].T + T_then[:3, 3]
    return (p_w - T_now[:3, 3]) @ T_now[:3, :3]


def run_sequence(t, pts, valid, T, reset_at=None):
    """Steps the transform through a sequence; ``reset_at[s] = (mask, pts, valid, T)`` resets
    the masked envs right after step ``s`` (as TorchRL does: step all, then reset some), the
    masked rows of the reset observation taken from the given arrays."""
    outs, resets = [], {}
    B = pts.shape[1]
    for s in range(pts.shape[0]):
        td = obs(pts[s], valid[s], T[s])
        td = t._reset(TensorDict({}, [B]), td) if s == 0 else t(td)
        outs.append({k: td[k].clone() for k in td.keys()})
        if reset_at is not None and s in reset_at:
            mask, rp, rv, rT = reset_at[s]
            m = np.asarray(mask)
            td = obs(np.where(m[:, None, None], rp, pts[s]), np.where(m, rv, valid[s]),
                     np.where(m[:, None, None], rT, T[s]))
            td = t._reset(TensorDict({"_reset": torch.as_tensor(m).unsqueeze(-1)}, [B]), td)
            resets[s] = {k: td[k].clone() for k in td.keys()}
    return (outs, resets) if reset_at is not None else outs


VALID = np.array(
    [  # per step (rows), per env (cols)
        [1, 0, 1, 1],
        [1, 0, 0, 1],
        [0, 0, 0, 1],
        [0, 0, 0, 0],
        [0, 0, 1, 0],
        [1, 0, 0, 0],
        [0, 0, 0, 0],
        [0, 0, 0, 1],
    ],
    dtype=bool,
)


def measured_sequence(seed):
    """Camera poses and Sigma Point measurements over the VALID pattern; invalid measurements
    are zeros, as SigmaPointTransform writes them. ``(steps, B, T, pts)``."""
    rng = np.random.default_rng(seed)
    steps, B = VALID.shape
    T = random_poses(rng, steps, B)
    pts = rng.normal(size=(steps, B, 7, 3))
    pts[~VALID] = 0.0
    return steps, B, T, pts


def test_carried_points_equal_numpy_ego_motion_without_drift():
    steps, B, T, pts = measured_sequence(0)
    t = BlindSpotDrift(enabled=False, blind_key="blind", seen_key="seen")
    outs = run_sequence(t, pts, VALID, T)
    for b in range(B):
        last = None
        for s in range(steps):
            out = outs[s]["sigma_points"][b].double().numpy()
            if VALID[s, b]:
                last = s
                np.testing.assert_array_equal(out, pts[s, b].astype(np.float32))
            elif last is None:
                np.testing.assert_array_equal(out, 0.0)
                assert not outs[s]["seen"][b]
            else:
                want = np_carry(pts[last, b], T[last, b], T[s, b])
                np.testing.assert_allclose(out, want, atol=2e-5)
                assert outs[s]["seen"][b]
            assert bool(outs[s]["blind"][b]) == (not VALID[s, b])


def test_drift_is_one_bounded_vector_per_env_and_resets_on_recovery():
    steps, B, T, pts = measured_sequence(1)
    carry = run_sequence(BlindSpotDrift(enabled=False), pts, VALID, T)
    drift = run_sequence(BlindSpotDrift(sigma=0.04, d_max=0.05, seed=3), pts, VALID, T)
    for s in range(steps):
        d = (drift[s]["sigma_points"] - carry[s]["sigma_points"]).numpy()
        for b in range(B):
            if VALID[s, b] or not VALID[: s + 1, b].any():
                np.testing.assert_array_equal(d[b], 0.0)
            else:
                # a rigid shift: the same 3-vector on all 7 points, bounded elementwise
                np.testing.assert_allclose(d[b], np.broadcast_to(d[b, :1], d[b].shape), atol=1e-5)
                assert np.abs(d[b]).max() <= 0.05 + 1e-6
                assert np.abs(d[b]).max() > 0.0


def test_compiled_step_equals_eager():
    # compile=True: blind_spot_step through torch.compile gives the eager outputs (same draws)
    steps, B, T, pts = measured_sequence(2)
    for enabled in (True, False):
        eager = run_sequence(BlindSpotDrift(sigma=0.04, d_max=0.05, seed=3, enabled=enabled), pts, VALID, T)
        tf = BlindSpotDrift(sigma=0.04, d_max=0.05, seed=3, enabled=enabled, compile=True)
        assert tf.compiled
        compiled = run_sequence(tf, pts, VALID, T)
        for s in range(steps):
            torch.testing.assert_close(compiled[s]["sigma_points"], eager[s]["sigma_points"], rtol=1e-5, atol=1e-6)
    assert not BlindSpotDrift().compiled
    # the partial reset too (blind_spot_reset): resets of different worlds after steps 3 and 6
    mask3 = np.zeros(B, dtype=bool)
    mask3[0] = True
    reset_at = {3: (mask3, pts[0], VALID[0], T[3]), 6: (~mask3, pts[1], VALID[1], T[6])}
    eager, e_resets = run_sequence(BlindSpotDrift(sigma=0.04, d_max=0.05, seed=3), pts, VALID, T, reset_at)
    tf = BlindSpotDrift(sigma=0.04, d_max=0.05, seed=3, compile=True)
    compiled, c_resets = run_sequence(tf, pts, VALID, T, reset_at)
    for s in range(steps):
        torch.testing.assert_close(compiled[s]["sigma_points"], eager[s]["sigma_points"], rtol=1e-5, atol=1e-6)
    for s in reset_at:
        torch.testing.assert_close(c_resets[s]["sigma_points"], e_resets[s]["sigma_points"], rtol=1e-5, atol=1e-6)
    assert tf._reset_fn is not BlindSpotDrift._pure_reset


def test_drift_statistics_and_fresh_start_after_recovery():
    E = 20000
    t = BlindSpotDrift(sigma=0.01, d_max=0.10, seed=0)
    T = torch.eye(4).expand(E, 4, 4).clone()
    pts = torch.randn(E, 7, 3)
    on = torch.ones(E, dtype=torch.bool)
    off = torch.zeros(E, dtype=torch.bool)
    zeros = torch.zeros(E, 7, 3)
    t._reset(TensorDict({}, [E]), obs(pts, on, T))
    for _ in range(4):
        out = t(obs(zeros, off, T))["sigma_points"]
    d = (out - pts)[:, 0]  # static camera: output = memory + d
    # 4 unclipped increments of std 0.01 -> std 0.02 per component, zero mean
    assert abs(d.std().item() - 0.02) < 0.0008 and abs(d.mean().item()) < 0.0005
    # tracking recovers: output = input, then a fresh walk (std 0.01 after one blind step)
    new = torch.randn(E, 7, 3)
    out = t(obs(new, on, T))["sigma_points"]
    assert torch.equal(out, new)
    out = t(obs(zeros, off, T))["sigma_points"]
    d = (out - new)[:, 0]
    assert abs(d.std().item() - 0.01) < 0.0004


def test_drift_clip_is_elementwise_and_active():
    E = 2000
    t = BlindSpotDrift(sigma=0.05, d_max=0.10, seed=1)
    T = torch.eye(4).expand(E, 4, 4).clone()
    pts = torch.randn(E, 7, 3)
    t._reset(TensorDict({}, [E]), obs(pts, torch.ones(E, dtype=torch.bool), T))
    off = torch.zeros(E, dtype=torch.bool)
    worst = 0.0
    for _ in range(40):
        out = t(obs(torch.zeros(E, 7, 3), off, T))["sigma_points"]
        d = (out - pts)[:, 0]
        worst = max(worst, d.abs().max().item())
    assert worst <= 0.10 + 1e-6
    at_bound = d.abs() > 0.0999
    assert at_bound.float().mean() > 0.2  # many components sit on the bound...
    assert (at_bound.sum(-1) == 1).any()  # ...independently of the other components


def test_partial_reset_leaves_other_envs_untouched():
    steps, B, T, pts = measured_sequence(2)
    mask = np.array([False, False, True, True])
    reset_pts = np.random.default_rng(20).normal(size=(B, 7, 3))
    reset_valid = np.array([True, True, True, False])
    reset_pts[~reset_valid] = 0.0
    ref = run_sequence(BlindSpotDrift(seed=5, seen_key="seen"), pts, VALID, T)
    got, resets = run_sequence(
        BlindSpotDrift(seed=5, seen_key="seen"), pts, VALID, T, reset_at={3: (mask, reset_pts, reset_valid, T[3])}
    )
    for s in range(steps):
        np.testing.assert_array_equal(got[s]["sigma_points"][~mask].numpy(), ref[s]["sigma_points"][~mask].numpy())
    # the reset output: the reset observation where valid, zeros where not; others unchanged
    r = resets[3]["sigma_points"].numpy()
    np.testing.assert_array_equal(r[2], reset_pts[2].astype(np.float32))
    np.testing.assert_array_equal(r[3], 0.0)
    np.testing.assert_array_equal(r[~mask], ref[3]["sigma_points"][~mask].numpy())
    # env 3 has seen nothing since its reset until its next valid input (step 7)
    for s in (4, 5, 6):
        assert (got[s]["sigma_points"][3] == 0).all() and not got[s]["seen"][3]
    assert not (ref[5]["sigma_points"][3] == 0).all()
    assert got[7]["seen"][3]
    # env 2 carries its reset observation: at step 4 it is valid again (input passes through),
    # at step 5 it is blind and carries the step-4 input
    np.testing.assert_allclose(
        got[5]["sigma_points"][2].double().numpy(), np_carry(pts[4, 2], T[4, 2], T[5, 2]), atol=0.1 + 1e-5
    )


def test_in_transformed_env_carry_matches_numpy():
    base = DummyPointCloudEnv(batch_size=(6,), episode_len=(6, 12), yaw_rate=0.45, wobble=0.05, seed=3)
    env = TransformedEnv(
        base,
        Compose(
            SigmaPointTransform(min_visible=5, seed=1),
            BlindSpotDrift(out_keys=("sigma_obs",), enabled=False, blind_key="blind"),
        ),
    )
    check_env_specs(env)
    r = env.rollout(40, break_when_any_done=False)
    valid = r["sigma_valid"].numpy()
    done = r["next", "done"].squeeze(-1).numpy()
    assert done.any() and (~valid).mean() > 0.1 and valid.mean() > 0.3
    T = r["T_world_cam"].double().numpy()
    sig = r["sigma_points"].double().numpy()
    out = r["sigma_obs"].double().numpy()
    checked = 0
    for b in range(6):
        last = None
        for s in range(40):
            if s > 0 and done[b, s - 1]:
                last = None  # a new episode starts at s
            if valid[b, s]:
                last = s
                np.testing.assert_allclose(out[b, s], sig[b, s], atol=1e-6)
            elif last is None:
                np.testing.assert_array_equal(out[b, s], 0.0)
            else:
                np.testing.assert_allclose(out[b, s], np_carry(sig[b, last], T[b, last], T[b, s]), atol=5e-5)
                checked += 1
    assert checked > 10
    assert torch.equal(r["blind"], ~r["sigma_valid"])


@requires_cuda
def test_cuda_matches_cpu_without_host_sync():
    steps, B, T, pts = measured_sequence(7)
    ref = run_sequence(BlindSpotDrift(enabled=False), pts, VALID, T)
    for enabled in (False, True):
        t = BlindSpotDrift(enabled=enabled, blind_key="blind", seen_key="seen")
        t._reset(TensorDict({}, [B], device="cuda"), obs(pts[0], VALID[0], T[0]).to("cuda"))
        outs = [None]
        with no_host_sync():
            for s in range(1, steps):
                outs.append(t(obs(pts[s], VALID[s], T[s]).to("cuda"))["sigma_points"])
            mask = torch.ones(B, dtype=torch.bool, device="cuda")
            t._reset(TensorDict({"_reset": mask}, [B], device="cuda"), obs(pts[0], VALID[0], T[0]).to("cuda"))
        if not enabled:
            for s in range(1, steps):
                torch.testing.assert_close(outs[s].cpu(), ref[s]["sigma_points"], atol=1e-4, rtol=1e-4)
