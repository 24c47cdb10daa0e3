"""The element-wise small-matrix helpers of ``siglona.transforms.geometry`` against float64 NumPy."""

import numpy as np
import pytest
import torch

from siglona.transforms.geometry import rotate_vectors, small_matmul, transform_points


@pytest.mark.parametrize("a_shape,b_shape", [((5, 3, 3), (5, 3, 3)), ((2, 5, 4, 4), (5, 4, 4)),
                                             ((6, 3, 3), (6, 3, 1)), ((4, 2, 3), (1, 3, 5))])
def test_small_matmul_is_the_matrix_product(a_shape, b_shape):
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=a_shape), rng.normal(size=b_shape)
    got = small_matmul(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32))
    ref = np.matmul(a, b)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got.double().numpy(), ref, rtol=1e-5, atol=1e-5)


def test_rotate_and_transform_points_apply_R_then_t():
    rng = np.random.default_rng(1)
    T = np.zeros((7, 4, 4))
    T[:, :3, :3] = rng.normal(size=(7, 3, 3))  # any matrix: the helpers do not assume a rotation
    T[:, :3, 3] = rng.normal(size=(7, 3))
    T[:, 3, 3] = 1.0
    p = rng.normal(size=(7, 50, 3))
    Tt, pt = torch.tensor(T, dtype=torch.float32), torch.tensor(p, dtype=torch.float32)
    ref_rot = np.einsum("nij,npj->npi", T[:, :3, :3], p)
    np.testing.assert_allclose(rotate_vectors(Tt, pt).double().numpy(), ref_rot, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(rotate_vectors(Tt[:, :3, :3], pt).double().numpy(), ref_rot, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(transform_points(Tt, pt).double().numpy(), ref_rot + T[:, None, :3, 3],
                               rtol=1e-5, atol=1e-5)
