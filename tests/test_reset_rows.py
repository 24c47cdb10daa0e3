"""Reset rows at a fixed capacity (siglona.transforms._rows, env.reset_capacity): the compaction
against NumPy, the choice between the compacted and the full computation, and the Sigma Points and
the SigLoMa pipeline with it against the same without it."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from _dummy_env import requires_cuda
from siglona.transforms import SigmaPointTransform, compute_sigma_points
from siglona.transforms._rows import conditional_nodes_available, on_reset_rows, reset_rows
from test_sigma_points import ellipsoid_clouds


@pytest.mark.parametrize("seed", range(6))
def test_reset_rows_are_the_first_set_rows_in_order(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 40))
    mask = rng.random(n) < rng.choice([0.0, 0.1, 0.5, 1.0])
    for cap in (1, 3, n, n + 2):
        index, fits = reset_rows(torch.from_numpy(mask), cap)
        rows = np.flatnonzero(mask)
        assert index.shape == (cap,) and index.dtype == torch.long
        assert bool(fits) == (rows.size <= cap)
        k = min(rows.size, cap)
        np.testing.assert_array_equal(index[:k].numpy(), rows[:k])
        # the spare slots repeat the first row (row 0 when none is set)
        np.testing.assert_array_equal(index[k:].numpy(), np.full(cap - k, rows[0] if rows.size else 0))


def test_reset_rows_bad_input():
    with pytest.raises(ValueError, match="flat bool mask"):
        reset_rows(torch.zeros(3, 2, dtype=torch.bool), 2)
    with pytest.raises(ValueError, match="capacity"):
        reset_rows(torch.zeros(3, dtype=torch.bool), 0)


def test_on_reset_rows_takes_the_compacted_rows_only_when_they_fit():
    # compact and full are told apart by their values: where the set rows fit the capacity they
    # come from compact(index) (row i of its result at index[i]); else every row from full()
    n = 10
    full = lambda: (torch.zeros(n, 2), torch.zeros(n, dtype=torch.bool))  # noqa: E731

    def compact(index):
        return 100.0 + index.float().unsqueeze(-1).expand(-1, 2), torch.ones(index.shape[0], dtype=torch.bool)

    for rows, cap in (([1, 4, 7], 3), ([1, 4, 7], 5), ([], 2), ([0, 2, 3, 5], 3)):
        mask = torch.zeros(n, dtype=torch.bool)
        mask[rows] = True
        x, flag = on_reset_rows(mask, cap, compact, full)
        assert x.shape == (n, 2) and flag.shape == (n,)
        if len(rows) <= cap:
            torch.testing.assert_close(x[rows], 100.0 + torch.tensor(rows, dtype=torch.float).unsqueeze(-1).expand(-1, 2))
            assert flag[rows].all()
        else:
            assert (x == 0).all() and not flag.any()
    # capacity 0 (off) or at least the batch: full() alone
    calls = []
    on_reset_rows(torch.ones(n, dtype=torch.bool), 0, lambda i: calls.append("compact"), full)
    on_reset_rows(torch.ones(n, dtype=torch.bool), n, lambda i: calls.append("compact"), full)
    assert calls == []


@pytest.mark.parametrize("rows", [[2], [0, 3, 5], [0, 1, 2, 3, 4, 5, 6, 7]])
def test_sigma_points_partial_reset_with_a_capacity_equals_without(rows):
    # a capacity of 3 rows: the first two masks fit, the third (every row) does not
    rng = np.random.default_rng(11)
    p, n = ellipsoid_clouds(rng, 8)
    td = TensorDict({"points_c": torch.from_numpy(p), "normals_c": torch.from_numpy(n)}, [8])
    outs = []
    for cap in (0, 3):
        t = SigmaPointTransform(alpha_key="alpha", uvd_key="uvd", seed=3, reset_capacity=cap)
        t._reset(TensorDict({}, [8]), td.clone())  # the first reset allocates the state
        mask = torch.zeros(8, dtype=torch.bool)
        mask[rows] = True
        outs.append(t._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [8]), td.clone()))
    a, b = outs
    assert torch.equal(a["alpha"], b["alpha"])  # the same draws
    for key in ("sigma_points", "sigma_valid", "uvd"):
        torch.testing.assert_close(b[key][rows], a[key][rows], rtol=1e-6, atol=1e-7)
    # and both are the Sigma Points of the reset rows' clouds with their new spread factor
    ref, valid, _, _ = compute_sigma_points(td["points_c"][rows], td["normals_c"][rows], a["alpha"][rows])
    torch.testing.assert_close(b["sigma_points"][rows], ref)
    assert torch.equal(b["sigma_valid"][rows], valid) and valid.all()


def test_sigma_points_reset_capacity_bad_value():
    for bad in (-1, 2.5, True, "8"):
        with pytest.raises(ValueError, match="reset_capacity"):
            SigmaPointTransform(reset_capacity=bad)


def test_siglona_pipeline_with_a_reset_capacity_gives_the_same_rollout():
    # env.reset_capacity=2 with 8 worlds and short staggered episodes: some steps reset at most 2
    # worlds (the compacted view and Sigma Points), others more (the full computation). Every key
    # of every step equals that of the same run without it, through sync-free partial resets.
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from siglona.runner import make_env

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    envs = []
    for cap in (0, 2):
        with initialize_config_dir(config_dir=conf, version_base="1.3"):
            cfg = compose("config", overrides=[
                "device=cpu", "env.num_envs=8", "task.objects.variants=1", "task.episode_s=0.12",
                "task.stagger_start=true", "env.sync_free_reset=true", f"env.reset_capacity={cap}"])
        envs.append(make_env(cfg, "cpu"))
    assert envs[1].base_env.cfg.reset_capacity == 2
    assert [t.reset_capacity for t in envs[1].transform if type(t).__name__ == "SigmaPointTransform"] == [2]
    gen = torch.Generator().manual_seed(2)
    actions = [0.4 * (2 * torch.rand(8, 4, generator=gen) - 1) for _ in range(14)]
    runs = []
    for env in envs:
        env.set_seed(0)
        td, steps = env.reset(), []
        for a in actions:
            td.set("action", a)
            out, td = env.step_and_maybe_reset(td)
            steps.append(out.clone())
        runs.append(steps)
    ends = [int(s["next", "done"].sum()) for s in runs[0]]
    assert any(0 < e <= 2 for e in ends) and any(e > 2 for e in ends), ends  # both branches ran
    for i, (a, b) in enumerate(zip(*runs)):
        keys = a.keys(include_nested=True, leaves_only=True)
        assert set(keys) == set(b.keys(include_nested=True, leaves_only=True))
        for k in keys:
            torch.testing.assert_close(b.get(k), a.get(k), rtol=1e-6, atol=1e-6, msg=lambda m: f"step {i}, {k}: {m}")


def test_env_reset_capacity_bad_value():
    from siglona.envs.loco_manip import LocoManipConfig

    for bad in (-1, 1.5, "many"):
        with pytest.raises(ValueError, match="env.reset_capacity"):
            LocoManipConfig(reset_capacity=bad)


@requires_cuda
@pytest.mark.skipif(not conditional_nodes_available(), reason="this torch has no conditional CUDA graph nodes")
def test_on_reset_rows_graph_replays_take_the_branch_of_their_mask():
    # captured once, replayed with masks that fit the capacity and masks that do not: the graph's
    # conditional nodes take the compacted rows or every row, as the eager form does
    dev = torch.device("cuda")
    n, cap = 64, 4
    x = torch.randn(n, 3, device=dev)
    mask = torch.zeros(n, dtype=torch.bool, device=dev)

    def full():
        return (x * 2.0, x.sum(-1) > 0)

    def compact(index):
        xi = x.index_select(0, index)
        return (xi * 2.0, xi.sum(-1) > 0)

    for _ in range(2):  # warm-up on a side stream, as torch's graph docs ask
        on_reset_rows(mask, cap, compact, full)
    torch.cuda.synchronize()
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outs = on_reset_rows(mask, cap, compact, full)
    rng = np.random.default_rng(0)
    for k in (0, 1, 4, 5, 64, 3):
        rows = torch.from_numpy(rng.choice(n, k, replace=False)).to(dev)
        mask.zero_()
        mask[rows] = True
        x.copy_(torch.randn(n, 3, device=dev))
        graph.replay()
        ref = on_reset_rows(mask, cap, compact, full)
        for got, want in zip(outs, ref):
            assert torch.equal(got[mask], want[mask]), k
        if k > cap:  # every row from the full branch
            assert torch.equal(outs[0], ref[0])
        else:  # the compacted branch writes zeros outside the rows (and the spare slots' row)
            spare = torch.zeros(n, dtype=torch.bool, device=dev)
            spare[0] = k == 0
            assert (outs[0][~mask & ~spare] == 0).all()
