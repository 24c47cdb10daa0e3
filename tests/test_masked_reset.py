"""The reset's view and Sigma Points for the reset rows only (the speed plan's masked_reset) and the
step's view and moments as Warp kernels (warp_perception): the kernels against the torch
computations, and the SigLoMa pipeline with them against the same without."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from _dummy_env import no_host_sync, requires_cuda
from _plans import SYNC_FREE
from siglona.transforms import PinholeIntrinsics, SigmaPointTransform, compute_sigma_points, visibility_weights
from siglona.transforms.masked import masked_moments
from test_sigma_points import ellipsoid_clouds, np_sigma

K = PinholeIntrinsics()


def test_masked_moments_give_the_sigma_points_of_the_rows_of_the_mask():
    # float64 NumPy Sigma Points (test_sigma_points.np_sigma) of the masked rows from the kernel's
    # moments; the other rows are those of an empty cloud (zeros)
    from siglona.transforms.sigma_points import sigma_points_from_moments

    rng = np.random.default_rng(3)
    p, n = ellipsoid_clouds(rng, 7)
    p[5, :] += np.array([5.0, 0.0, 0.0], np.float32)  # out of the image: no visible point
    mask = torch.tensor([True, False, True, True, False, True, False])
    count, mu, cov = masked_moments(mask, torch.from_numpy(p), torch.from_numpy(n), K)
    alpha = torch.full((7,), 1.3)
    sigma, valid = sigma_points_from_moments(mu, cov, count, alpha)
    vis, _ = visibility_weights(torch.from_numpy(p), torch.from_numpy(n), K)
    assert torch.equal(count[mask], vis.sum(-1)[mask]) and (count[~mask] == 0).all()
    for i in range(7):
        if not mask[i]:
            assert (mu[i] == 0).all() and (cov[i] == 0).all() and not valid[i]
            continue
        ref, ok, _, _ = np_sigma(p[i], n[i], 1.3)
        assert bool(valid[i]) == ok
        # pairs (mu + a_k, mu - a_k) may come in either order: compare as sets of pairs
        got = sigma[i].double().numpy()
        assert np.allclose(got[0], ref[0], atol=1e-5)
        for k in range(3):
            a, b = got[1 + 2 * k], got[2 + 2 * k]
            ra, rb = ref[1 + 2 * k], ref[2 + 2 * k]
            assert (np.allclose(a, ra, atol=1e-4) and np.allclose(b, rb, atol=1e-4)) or \
                   (np.allclose(a, rb, atol=1e-4) and np.allclose(b, ra, atol=1e-4)), (i, k)
    assert valid[[0, 2, 3]].all() and not valid[5]


def test_kernels_threads_argument_bad_value():
    from siglona.envs.view import reset_view
    from siglona.transforms.masked import moment_sums

    pts = torch.zeros(2, 10, 3)
    with pytest.raises(ValueError, match=r"threads must be a positive int \(threads a cloud\), got 0"):
        moment_sums(torch.ones(2, dtype=torch.bool), pts, pts, K, threads=0)
    with pytest.raises(ValueError, match=r"threads must be a positive int \(threads a cloud\), got 2.5"):
        reset_view(torch.ones(2, dtype=torch.bool), torch.eye(3).expand(2, 3, 3), torch.zeros(2, 3),
                   torch.zeros(2, dtype=torch.int32), pts, pts, K, threads=2.5)


@pytest.mark.parametrize("rows", [[2], [0, 3, 5], list(range(8))])
def test_sigma_points_masked_reset_equals_the_unmasked_one_at_the_reset_rows(rows):
    rng = np.random.default_rng(11)
    p, n = ellipsoid_clouds(rng, 8)
    td = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [8])
    outs = []
    for masked in (False, True):
        t = SigmaPointTransform(alpha_key="alpha", uvd_key="uvd", seed=3, masked_reset=masked)
        t._reset(TensorDict({}, [8]), td.clone())  # the first reset allocates the state
        mask = torch.zeros(8, dtype=torch.bool)
        mask[rows] = True
        outs.append(t._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [8]), td.clone()))
    a, b = outs
    assert torch.equal(a["alpha"], b["alpha"])  # the same draws
    for key in ("sigma_points", "uvd"):
        torch.testing.assert_close(b[key][rows], a[key][rows], rtol=1e-5, atol=1e-5)
    assert torch.equal(b["sigma_valid"][rows], a["sigma_valid"][rows]) and a["sigma_valid"][rows].all()
    ref, _, _, _ = compute_sigma_points(td["points_c"][rows], td["normals_c"][rows], a["alpha"][rows])
    torch.testing.assert_close(b["sigma_points"][rows], ref, rtol=1e-5, atol=1e-5)


def test_sigma_points_masked_reset_bad_value():
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="masked_reset"):
            SigmaPointTransform(masked_reset=bad)


def test_reset_view_kernel_matches_the_torch_view():
    # the env's reset view of the masked worlds (Warp) against its torch view of every world
    from siglona.envs.view import reset_view

    rng = np.random.default_rng(5)
    n, P, B = 6, 300, 2
    bank_p = torch.from_numpy(rng.normal(size=(B, P, 3)).astype(np.float32)) * 0.1
    bank_n = torch.nn.functional.normalize(bank_p + 0.01, dim=-1)
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=torch.Generator().manual_seed(0)), dim=-1)
    from siglona.envs.rotations import quat_to_mat

    M = quat_to_mat(q)
    t = torch.tensor([[0.1 * i - 0.2, 0.05, 1.0 + 0.2 * i] for i in range(n)])
    obj = torch.tensor([0, 1, 1, 0, 1, 0])
    mask = torch.tensor([True, True, False, True, False, True])
    pts, nrm, count = reset_view(mask, M, t, obj, bank_p, bank_n, K)
    rot = lambda R, v: v[..., 0:1] * R[:, None, :, 0] + v[..., 1:2] * R[:, None, :, 1] + v[..., 2:3] * R[:, None, :, 2]  # noqa: E731
    ref_p = rot(M, bank_p[obj]) + t[:, None]
    ref_n = rot(M, bank_n[obj])
    torch.testing.assert_close(pts[mask], ref_p[mask], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(nrm[mask], ref_n[mask], rtol=1e-6, atol=1e-6)
    vis, _ = visibility_weights(ref_p, ref_n, K)
    assert torch.equal(count[mask].long(), vis.sum(-1)[mask]) and (count[~mask] == 0).all()
    assert (count[mask] > 0).all()


def _same_rollouts(without, with_, seed):
    """Two SigLoMa pipelines of 8 worlds with short staggered episodes, in the forms of the speed
    plans ``without`` and ``with_``, 14 steps each from the same seeds: every key of every step
    equal up to the kernels' rounding. Returns the envs and the first run."""
    from _pipeline_runs import assert_same_steps, roll, siglona_envs

    envs = siglona_envs([[], []], 8, 0.12, speeds=[without, with_])
    runs = [roll(env, 14, seed=seed) for env in envs]

    def close(x, y, msg):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5, msg=lambda m: f"{msg}: {m}")

    assert_same_steps(runs[0], runs[1], close)
    return envs, runs[0]


def _sigma_transform(env):
    (t,) = [t for t in env.transform if type(t).__name__ == "SigmaPointTransform"]
    return t


def test_siglona_pipeline_with_masked_resets_gives_the_same_rollout():
    # the plan's masked_reset: the same rollout as without it, through sync-free partial resets of
    # one and of several worlds at a time
    envs, run = _same_rollouts(SYNC_FREE, SYNC_FREE.replace(masked_reset=True), seed=2)
    assert not envs[0].base_env.cfg.masked_reset and not _sigma_transform(envs[0]).masked_reset
    assert envs[1].base_env.cfg.masked_reset and _sigma_transform(envs[1]).masked_reset
    ends = [int(s["next", "done"].sum()) for s in run]
    assert any(e == 1 for e in ends) and any(e > 1 for e in ends), ends


@requires_cuda
def test_masked_kernels_on_cuda_match_the_cpu_and_read_nothing_on_the_host():
    # both kernels on a CUDA device, launched on torch's current stream, under torch's sync debug
    # mode (a host read raises), against the same kernels on the CPU
    from siglona.envs.view import reset_view

    rng = np.random.default_rng(8)
    p, n = ellipsoid_clouds(rng, 16)
    pts, nrm = torch.from_numpy(p), torch.from_numpy(n)
    mask = torch.from_numpy(rng.random(16) < 0.4)
    M = torch.eye(3).expand(16, 3, 3).contiguous()
    t = torch.zeros(16, 3)
    obj = torch.from_numpy(rng.integers(0, 16, 16))
    cpu = (masked_moments(mask, pts, nrm, K), reset_view(mask, M, t, obj, pts, nrm, K))
    dev = torch.device("cuda")
    args = [x.to(dev) for x in (mask, pts, nrm, M, t, obj)]
    torch.cuda.synchronize()
    with no_host_sync():
        gpu = (masked_moments(args[0], args[1], args[2], K),
               reset_view(args[0], args[3], args[4], args[5], args[1], args[2], K))
    torch.cuda.synchronize()
    m = mask
    for a, b in zip(cpu[0], gpu[0]):
        torch.testing.assert_close(b.cpu()[m], a[m], rtol=1e-4, atol=1e-6)
    for a, b in zip(cpu[1], gpu[1]):
        torch.testing.assert_close(b.cpu()[m], a[m], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("uint8", [False, True])
def test_reset_view_kernel_of_every_world_is_the_torch_view(uint8):
    # warp_perception: the step's view, every world in the mask (the env's uint8 mask of ones)
    from siglona.envs.rotations import quat_to_mat
    from siglona.envs.view import reset_view

    rng = np.random.default_rng(6)
    n, P, B = 5, 1000, 3
    bank_p = torch.from_numpy(rng.normal(size=(B, P, 3)).astype(np.float32)) * 0.1
    bank_n = torch.nn.functional.normalize(bank_p + 0.01, dim=-1)
    M = quat_to_mat(torch.nn.functional.normalize(torch.randn(n, 4, generator=torch.Generator().manual_seed(1)), dim=-1))
    t = torch.tensor([[0.1 * i - 0.2, -0.05, 0.8 + 0.3 * i] for i in range(n)])
    obj = torch.tensor([2, 0, 1, 2, 0])
    mask = torch.ones(n, dtype=torch.uint8) if uint8 else torch.ones(n, dtype=torch.bool)
    pts, nrm, count = reset_view(mask, M, t, obj, bank_p, bank_n, K)
    ref_p = torch.einsum("nij,npj->npi", M.double(), bank_p[obj].double()) + t[:, None].double()
    ref_n = torch.einsum("nij,npj->npi", M.double(), bank_n[obj].double())
    torch.testing.assert_close(pts.double(), ref_p, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(nrm.double(), ref_n, rtol=1e-6, atol=1e-6)
    vis, _ = visibility_weights(pts, nrm, K)
    assert torch.equal(count.long(), vis.sum(-1)) and (count > 0).all() and (count < P).all()


def test_sigma_points_warp_step_equals_the_torch_step_and_the_float64_reference():
    # SigmaPointTransform(warp_step=True): a step's moments of every row in one Warp kernel,
    # against the torch step of the same transform and the float64 NumPy Sigma Points
    rng = np.random.default_rng(12)
    p, n = ellipsoid_clouds(rng, 6)
    p[4, :] += np.array([5.0, 0.0, 0.0], np.float32)  # out of the image: invalid
    td = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [6])
    outs = [SigmaPointTransform(alpha_key="alpha", uvd_key="uvd", seed=4, warp_step=w)(td.clone()) for w in (False, True)]
    a, b = outs
    assert torch.equal(a["alpha"], b["alpha"]) and torch.equal(a["sigma_valid"], b["sigma_valid"])
    assert a["sigma_valid"].sum() == 5 and not b["sigma_valid"][4] and (b["sigma_points"][4] == 0).all()
    for key in ("sigma_points", "uvd"):
        torch.testing.assert_close(b[key], a[key], rtol=1e-5, atol=1e-5)
    for i in range(6):
        ref, ok, _, _ = np_sigma(p[i], n[i], float(a["alpha"][i]))
        assert bool(b["sigma_valid"][i]) == ok
        if ok:  # pairs (mu + a_k, mu - a_k) in either order
            got = b["sigma_points"][i].double().numpy()
            assert np.allclose(got[0], ref[0], atol=1e-5)
            for k in range(3):
                x, y, rx, ry = got[1 + 2 * k], got[2 + 2 * k], ref[1 + 2 * k], ref[2 + 2 * k]
                assert (np.allclose(x, rx, atol=1e-4) and np.allclose(y, ry, atol=1e-4)) or \
                       (np.allclose(x, ry, atol=1e-4) and np.allclose(y, rx, atol=1e-4)), (i, k)


def test_sigma_points_warp_step_bad_value():
    for bad in (1, "yes", None):
        with pytest.raises(ValueError, match="warp_step"):
            SigmaPointTransform(warp_step=bad)


def test_siglona_pipeline_with_warp_perception_gives_the_same_rollout():
    # the plan's warp_perception (with masked_reset): the same rollout as the torch step's,
    # through steps and partial resets
    masked = SYNC_FREE.replace(masked_reset=True)
    envs, run = _same_rollouts(masked, masked.replace(warp_perception=True), seed=3)
    assert envs[1].base_env.cfg.warp_perception and _sigma_transform(envs[1]).warp_step
    assert not envs[0].base_env.cfg.warp_perception and not _sigma_transform(envs[0]).warp_step
    assert any(int(s["next", "done"].sum()) > 0 for s in run)
    assert any(bool(s["next", "sigma_valid"].any()) for s in run)  # the object is seen
