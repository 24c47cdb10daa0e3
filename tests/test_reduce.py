"""siglona.envs.reduce: sums and prefix sums over worlds in chunks, against float64 NumPy."""

import numpy as np
import pytest
import torch

from siglona.envs.reduce import WORLDS_PER_CHUNK, _chunks, world_cumsum, world_sum


@pytest.mark.parametrize("n", [64, 128, 200, 256, 8192, 8192 + WORLDS_PER_CHUNK])
@pytest.mark.parametrize("tail", [(), (3,), (7,)])
def test_world_sum_equals_the_plain_sum(n, tail):
    g = torch.Generator().manual_seed(n + len(tail))
    x = torch.randn(n, *tail, generator=g)
    got = world_sum(x)
    assert got.shape == tail
    np.testing.assert_allclose(got.double().numpy(), x.double().numpy().sum(0), rtol=1e-5, atol=1e-4)
    counts = (x > 0.3).long()  # integer counts: exact
    assert torch.equal(world_sum(counts), torch.as_tensor(counts.numpy().sum(0)))
    flags = (x > 0.3).float()
    assert torch.equal(world_sum(flags), torch.as_tensor(flags.numpy().astype(np.float64).sum(0)).float())


@pytest.mark.parametrize("n", [100, 128, 256, 1024, 8192])
def test_world_cumsum_equals_the_plain_prefix_sum(n):
    g = torch.Generator().manual_seed(n)
    fail = torch.rand(n, generator=g) < 0.2
    got = world_cumsum(fail.long())
    assert got.dtype == torch.long and torch.equal(got, torch.from_numpy(np.cumsum(fail.numpy().astype(np.int64))))
    x = torch.randn(n, generator=g)
    np.testing.assert_allclose(world_cumsum(x).double().numpy(), np.cumsum(x.double().numpy()), rtol=1e-5, atol=1e-4)


def test_chunks_only_for_whole_chunks():
    assert _chunks(8192) == 8192 // WORLDS_PER_CHUNK and _chunks(256) == 2
    assert _chunks(WORLDS_PER_CHUNK) == 0 and _chunks(200) == 0 and _chunks(64) == 0


def test_world_cumsum_names_a_wrong_shape():
    with pytest.raises(ValueError, match=r"one value a world \(\[worlds\]\), got shape \(4, 2\)"):
        world_cumsum(torch.zeros(4, 2))


def test_compiled_sums_equal_the_eager_ones():
    """What the compiled task step runs: the chunked sums through torch.compile (static shapes)."""
    g = torch.Generator().manual_seed(3)
    fail = torch.rand(1024, generator=g) < 0.3
    w = torch.randn(1024, 5, generator=g)

    def f(fail, w):
        return world_sum(fail.float()), world_cumsum(fail.long()), world_sum(w * fail.float().unsqueeze(-1))

    eager, compiled = f(fail, w), torch.compile(f, dynamic=False)(fail, w)
    assert torch.equal(eager[0], compiled[0]) and torch.equal(eager[1], compiled[1])
    torch.testing.assert_close(compiled[2], eager[2], rtol=1e-5, atol=1e-5)
