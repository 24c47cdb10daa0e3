"""SigmaPointTransform and compute_sigma_points against a float64 NumPy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from _dummy_env import DummyPointCloudEnv, no_host_sync, requires_cuda
from siglona.transforms import PinholeIntrinsics, SigmaPointTransform, compute_sigma_points, symmetric_eig3

K = PinholeIntrinsics()


# ---------------------------------------------------------------------------- NumPy reference
def np_visible_weights(p, n, near=1e-3):
    """Visibility and weights straight from the paper's definitions (float64)."""
    p = np.asarray(p, np.float64)
    n = np.asarray(n, np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K.fx * p[..., 0] / z + K.cx
        v = K.fy * p[..., 1] / z + K.cy
    ndotp = np.sum(n * p, -1)
    vis = (ndotp < 0) & (z > near) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
    r = np.linalg.norm(p, axis=-1)
    w = np.where(vis, np.maximum(0.0, -ndotp / r**3), 0.0)
    return vis, w


def np_sigma(p, n, alpha, min_visible=10):
    """One cloud ``(N, 3)`` -> (sigma (7, 3), valid, evals desc, evecs columns)."""
    vis, w = np_visible_weights(p, n)
    if vis.sum() < min_visible:
        return np.zeros((7, 3)), False, None, None
    p = np.asarray(p, np.float64)
    wn = w / w.sum()
    mu = wn @ p
    d = p - mu
    cov = (wn[:, None] * d).T @ d
    lam, E = np.linalg.eigh(cov)
    lam, E = lam[::-1], E[:, ::-1]
    pts = [mu]
    for k in range(3):
        a = alpha * np.sqrt(max(lam[k], 0.0)) * E[:, k]
        pts += [mu + a, mu - a]
    return np.stack(pts), True, lam, E


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def ellipsoid_clouds(rng, batch, n=400):
    """Anisotropic ellipsoid surfaces (distinct semi-axes) at random poses in front of the camera."""
    pts, nrm = [], []
    for _ in range(batch):
        axes = np.sort(rng.uniform(0.02, 0.15, 3))[::-1] * np.array([1.0, 0.7, 0.4])
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        R = random_rotation(rng)
        x = u * axes
        g = u / axes  # gradient of the implicit function -> outward normal
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.1, 0.1), rng.uniform(0.8, 2.0)])
        pts.append(x @ R.T + centre)
        nrm.append(g @ R.T)
    return np.stack(pts).astype(np.float32), np.stack(nrm).astype(np.float32)


# ---------------------------------------------------------------------------- unit tests
def test_visibility_mask_and_weights_match_reference():
    rng = np.random.default_rng(0)
    # points spread in and out of the frustum, some behind the camera, random normals
    p = np.stack(
        [rng.uniform(-3, 3, (6, 2000)), rng.uniform(-2, 2, (6, 2000)), rng.uniform(-1, 4, (6, 2000))], -1
    ).astype(np.float32)
    n = rng.normal(size=p.shape)
    n = (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)
    _, valid, vis, w = compute_sigma_points(torch.from_numpy(p), torch.from_numpy(n), 1.0)
    vis_ref, w_ref = np_visible_weights(p, n)
    assert 0.05 < vis_ref.mean() < 0.5  # the cloud really mixes visible and hidden points
    np.testing.assert_array_equal(vis.numpy(), vis_ref)
    np.testing.assert_allclose(w.numpy(), w_ref, rtol=1e-5, atol=1e-7)
    assert valid.all()


def test_sigma_points_match_reference_up_to_pair_order():
    rng = np.random.default_rng(1)
    p, n = ellipsoid_clouds(rng, 12)
    alpha = rng.uniform(1.0, 1.5, 12).astype(np.float32)
    sigma, valid, _, _ = compute_sigma_points(torch.from_numpy(p), torch.from_numpy(n), torch.from_numpy(alpha))
    check_against_reference(sigma, valid, p, n, alpha)


def test_compiled_transform_matches_reference():
    # compile=True: the same Sigma Points through torch.compile (fused kernels), checked against
    # the float64 reference with the alpha the transform drew.
    rng = np.random.default_rng(2)
    p, n = ellipsoid_clouds(rng, 12)
    td = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [12])
    tf = SigmaPointTransform(alpha_key="alpha", compile=True)
    assert tf.compiled
    out = tf(td.clone())
    check_against_reference(out["sigma_points"], out["sigma_valid"], p, n, out["alpha"].numpy())
    eager = SigmaPointTransform(alpha_key="alpha")(td.clone())
    torch.testing.assert_close(out["sigma_points"], eager["sigma_points"], rtol=1e-4, atol=1e-5)


def check_against_reference(sigma, valid, p, n, alpha):
    sigma = sigma.double().numpy()
    assert valid.all()
    for b in range(len(p)):
        ref, ok, lam, E = np_sigma(p[b], n[b], alpha[b])
        assert ok
        assert np.all(np.diff(lam) < 0) and lam[2] > 1e-7  # distinct eigenvalues: order is defined
        scale = np.linalg.norm(ref[1] - ref[0])
        np.testing.assert_allclose(sigma[b, 0], ref[0], atol=1e-5)
        for k in range(3):
            got = sigma[b, 1 + 2 * k : 3 + 2 * k]
            want = ref[1 + 2 * k : 3 + 2 * k]
            err = min(np.abs(got - want).max(), np.abs(got - want[::-1]).max())
            assert err < 2e-3 * scale + 2e-5, (b, k, err)
            # documented sign convention: the largest-|component| of s_k+ - mu is positive
            offset = got[0] - sigma[b, 0]
            assert offset[np.argmax(np.abs(offset))] > 0
        # s_k+ - mu = alpha sqrt(lambda_k) e_k: lengths give the eigenvalues, descending
        lengths = np.linalg.norm(sigma[b, 1::2] - sigma[b, 0], axis=-1)
        np.testing.assert_allclose(lengths, alpha[b] * np.sqrt(lam), rtol=1e-3)


@pytest.mark.parametrize("method", ["closed_form", "jacobi"])
def test_symmetric_eig3_matches_numpy_including_degenerate(method):
    rng = np.random.default_rng(2)
    X = rng.normal(size=(500, 3, 3))
    A = X @ X.transpose(0, 2, 1)
    Q = np.stack([random_rotation(rng) for _ in range(100)])

    def rotated(diag, k):
        return Q[:k] @ np.diag(diag) @ Q[:k].transpose(0, 2, 1)

    A[:100] = rotated([2.0, 2.0, 0.5], 100)  # repeated largest eigenvalue
    A[100:110] = 0.0
    A[110:120] = rotated([3.0, 3.0, 3.0], 10)  # a multiple of I
    A[120:130] = rotated([1.0, 1.0 + 1e-9, 0.3], 10)  # nearly repeated
    A[130:140] = rotated([1e-6, 2e-7, 0.0], 10)  # a small planar cloud
    A[140:150] = rotated([5.0, 1e-3, 1e-3], 10)  # repeated smallest eigenvalue
    evals, V = symmetric_eig3(torch.from_numpy(A), method=method)
    evals, V = evals.numpy(), V.numpy()
    ref = np.linalg.eigvalsh(A)[:, ::-1]
    np.testing.assert_allclose(evals, ref, atol=1e-10)
    np.testing.assert_allclose(V.transpose(0, 2, 1) @ V, np.broadcast_to(np.eye(3), V.shape), atol=1e-10)
    np.testing.assert_allclose(V @ (evals[:, :, None] * V.transpose(0, 2, 1)), A, atol=1e-10)
    lead = np.take_along_axis(V, np.abs(V).argmax(1)[:, None, :], 1)
    assert np.all(lead >= 0)
    # the eigenvector of a simple eigenvalue is unique up to sign: compare it where it is
    _, R = np.linalg.eigh(A[:100])  # ascending: column 0 belongs to the simple 0.5
    np.testing.assert_allclose(np.abs((V[:100, :, 2] * R[:, :, 0]).sum(-1)), 1.0, atol=1e-10)
    # float32 (the training dtype) to float32 precision
    e32, V32 = symmetric_eig3(torch.from_numpy(A).float(), method=method)
    np.testing.assert_allclose(e32.double().numpy(), ref, atol=2e-5 * np.abs(ref).max())


def test_symmetric_eig3_bad_input():
    with pytest.raises(ValueError, match="3, 3"):
        symmetric_eig3(torch.zeros(4, 2, 2))
    with pytest.raises(ValueError, match="method"):
        symmetric_eig3(torch.zeros(4, 3, 3), method="qr")


def test_invalid_is_finite_zeros():
    rng = np.random.default_rng(3)
    p, n = ellipsoid_clouds(rng, 4)
    p, n = torch.from_numpy(p), torch.from_numpy(n)
    p[0, :, 2] *= -1.0  # behind the camera
    p[1] = p[1] + torch.tensor([50.0, 0.0, 0.0])  # far out of the image
    n[2] = torch.nn.functional.normalize(p[2], dim=-1)  # every normal faces away
    p[3, 9:] = p[3, 9:] + torch.tensor([0.0, 0.0, -10.0])  # only 9 points left in front
    sigma, valid, vis, w = compute_sigma_points(p, n, 1.2, min_visible=10)
    assert not valid.any()
    assert torch.isfinite(sigma).all() and (sigma == 0).all()
    assert torch.isfinite(w).all()
    # degenerate: all visible points at one place -> finite, not valid (no 2-D spread)
    q = torch.zeros(1, 20, 3) + torch.tensor([0.0, 0.0, 1.0])
    m = torch.zeros(1, 20, 3) + torch.tensor([0.0, 0.0, -1.0])
    s, ok, _, _ = compute_sigma_points(q, m, 1.3)
    assert not ok.any() and torch.isfinite(s).all() and (s == 0).all()


def test_transform_alpha_per_env_and_partial_reset():
    rng = np.random.default_rng(4)
    p, n = ellipsoid_clouds(rng, 6)
    td = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [6])
    t = SigmaPointTransform(alpha_key="alpha", uvd_key="uvd", seed=3)
    out = t._reset(TensorDict({}, [6]), td.clone())
    a0 = out["alpha"].clone()
    assert ((a0 >= 1.0) & (a0 < 1.5)).all() and a0.unique().numel() == 6
    out = t(td.clone())  # a step keeps alpha
    torch.testing.assert_close(out["alpha"], a0)
    mask = torch.tensor([False, True, False, False, True, False])
    out = t._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [6]), td.clone())
    assert torch.equal(out["alpha"][~mask], a0[~mask])
    assert (out["alpha"][mask] != a0[mask]).all()
    # sigma points use the stored alpha; uvd is their projection
    ref, _, _, _ = compute_sigma_points(td["points_c"], td["normals_c"], out["alpha"])
    torch.testing.assert_close(out["sigma_points"], ref)
    s = out["sigma_points"]
    torch.testing.assert_close(out["uvd"][..., 0], K.fx * s[..., 0] / s[..., 2] + K.cx)
    torch.testing.assert_close(out["uvd"][..., 1], K.fy * s[..., 1] / s[..., 2] + K.cy)
    torch.testing.assert_close(out["uvd"][..., 2], s[..., 2])


def test_alpha_distribution_uniform():
    t = SigmaPointTransform(alpha_key="alpha", seed=0)
    td = TensorDict({"points_c": torch.zeros(20000, 12, 3), "normals_c": torch.zeros(20000, 12, 3)}, [20000])
    a = t._reset(TensorDict({}, [20000]), td)["alpha"]
    assert a.min() >= 1.0 and a.max() < 1.5
    assert abs(a.mean().item() - 1.25) < 0.005
    assert abs(a.std().item() - 0.5 / np.sqrt(12)) < 0.005


def test_any_batch_shape():
    rng = np.random.default_rng(5)
    p, n = ellipsoid_clouds(rng, 6)
    td = TensorDict({"points_c": torch.from_numpy(p).reshape(2, 3, -1, 3),
                     "normals_c": torch.from_numpy(n).reshape(2, 3, -1, 3)}, [2, 3])
    out = SigmaPointTransform()(td)
    assert out["sigma_points"].shape == (2, 3, 7, 3) and out["sigma_valid"].shape == (2, 3)


# ---------------------------------------------------------------------------- inside an env
@pytest.mark.parametrize("batch_size", [(4,), (2, 3)])
def test_in_transformed_env_specs_and_partial_resets(batch_size):
    env = TransformedEnv(
        DummyPointCloudEnv(batch_size=batch_size, episode_len=(3, 6), seed=1),
        SigmaPointTransform(uvd_key="sigma_uvd", alpha_key="alpha", seed=2),
    )
    check_env_specs(env)
    r = env.rollout(16, break_when_any_done=False)
    done = r["next", "done"].squeeze(-1)
    assert done.any()  # partial resets happened
    alpha = r["alpha"]
    # alpha is constant inside an episode and redrawn after each reset
    same = alpha[..., 1:] == alpha[..., :-1]
    assert torch.equal(same, ~done[..., :-1])
    # the values written equal the pure function on the same inputs
    ref, valid, _, _ = compute_sigma_points(r["points_c"], r["normals_c"], alpha)
    torch.testing.assert_close(r["sigma_points"], ref)
    assert torch.equal(r["sigma_valid"], valid)
    assert valid.float().mean() > 0.5


@requires_cuda
def test_cuda_matches_cpu_without_host_sync():
    rng = np.random.default_rng(6)
    p, n = ellipsoid_clouds(rng, 32)
    cpu = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [32])
    dev = cpu.to("cuda")
    t = SigmaPointTransform(uvd_key="uvd", alpha_range=(1.3, 1.3))
    t._reset(TensorDict({}, [32], device="cuda"), dev.clone())
    mask = torch.zeros(32, 1, dtype=torch.bool, device="cuda")
    mask[3] = True
    with no_host_sync():
        out = t(dev.clone())
        t._reset(TensorDict({"_reset": mask}, [32], device="cuda"), dev.clone())
    ref = SigmaPointTransform(uvd_key="uvd", alpha_range=(1.3, 1.3))(cpu.clone())
    assert out["sigma_points"].device.type == "cuda"
    torch.testing.assert_close(out["sigma_points"].cpu(), ref["sigma_points"], atol=1e-4, rtol=1e-4)
    assert torch.equal(out["sigma_valid"].cpu(), ref["sigma_valid"])


def _sphere_cloud(radius, center, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    nrm = torch.randn(n, 3, generator=g, dtype=torch.float64)
    nrm = nrm / nrm.norm(dim=-1, keepdim=True)
    return torch.tensor(center, dtype=torch.float64) + radius * nrm, nrm


def test_sphere_seen_from_the_front_centres_s0_in_the_visible_cap():
    r, d = 0.05, 1.0
    pts, nrm = _sphere_cloud(r, [0.0, 0.0, d])
    sigma, valid, visible, _ = compute_sigma_points(pts, nrm, 1.2)
    assert valid
    s0 = sigma[0]
    # on the optical axis, between the cap's apex (d - r) and its base plane (d - r^2 / d)
    assert abs(float(s0[0])) < 2e-3 and abs(float(s0[1])) < 2e-3
    assert d - r <= float(s0[2]) <= d - r * r / d
    # the visible set is exactly the cap facing the camera
    cosang = ((pts - torch.tensor([0.0, 0, d], dtype=torch.float64)) / r * (-pts / pts.norm(dim=-1, keepdim=True))).sum(-1)
    np.testing.assert_array_equal(visible.numpy(), (cosang > 0).numpy())


@pytest.mark.parametrize("case", ["none", "one", "two", "collinear", "nan_normals", "coincident"])
def test_degenerate_inputs_are_finite_and_invalid(case):
    n = 50
    pts = torch.zeros(n, 3)
    pts[:, 2] = 1.0
    nrm = torch.zeros(n, 3)
    nrm[:, 2] = -1.0
    if case == "none":
        nrm[:, 2] = 1.0  # every point faces away
    elif case in ("one", "two"):
        nrm[:, 2] = 1.0
        k = 1 if case == "one" else 2
        nrm[:k, 2] = -1.0
        pts[:k, 0] = torch.tensor([0.0, 0.01])[:k]
    elif case == "collinear":
        pts[:, 0] = torch.linspace(-0.1, 0.1, n)
    elif case == "nan_normals":
        nrm[:] = float("nan")
        pts[:, 0] = torch.linspace(-0.1, 0.1, n)
        pts[:, 1] = torch.linspace(0.1, -0.1, n) ** 2
    sigma, valid, _, _ = compute_sigma_points(pts, nrm, 1.2)
    assert not bool(valid) and torch.isfinite(sigma).all()
