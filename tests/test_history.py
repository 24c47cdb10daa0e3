"""HistoryStack: which frames each window holds, padding, partial resets, specs."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from _dummy_env import DummyPointCloudEnv, no_host_sync, requires_cuda
from siglona.transforms import HistoryStack, SigmaPointTransform


def frame(values, shape=(7, 3)):
    """Per-env frames whose every entry equals the env's value (so windows read as numbers)."""
    v = torch.as_tensor(values, dtype=torch.float32)
    return v.reshape(v.shape + (1,) * len(shape)).expand(v.shape + shape).clone()


def td(values):
    v = frame(values)
    return TensorDict({"sigma_points": v}, list(v.shape[:-2]))


def window_values(x):
    return x[..., 0].numpy()  # [*B, len] (all features equal)


def expected_strided(c, s, L, pad, first, f=lambda k: float(k)):
    """The documented long window of long_mode="strided", with frame values f(step)."""
    padv = first if pad == "first" else 0.0
    if c % s == 0:
        steps = [s * (c // s - j) for j in range(L - 1, -1, -1)]
        vals = [f(k) if k >= 0 else padv for k in steps]
    else:
        m = (c - 1) // s
        steps = [s * (m - j) for j in range(L - 2, -1, -1)]
        vals = [f(k) if k >= 0 else padv for k in steps] + [f(c)]
    return vals


@pytest.mark.parametrize("pad", ["zero", "first"])
def test_sliding_windows_hold_the_documented_frames(pad):
    # frame value at step c is 100 + c, so padding (0 or the first frame 100) is distinguishable
    h = HistoryStack(short_len=5, long_len=4, long_stride=3, pad=pad)
    out = h._reset(TensorDict({}, [1]), td([100.0]))
    for c in range(0, 16):
        if c > 0:
            out = h(td([100.0 + c]))
        short = window_values(out["sigma_short"])[0]
        long = window_values(out["sigma_long"])[0]
        first = 100.0
        want_s = [100.0 + (c - o) if c - o >= 0 else (first if pad == "first" else 0.0) for o in [4, 3, 2, 1, 0]]
        want_l = [100.0 + (c - o) if c - o >= 0 else (first if pad == "first" else 0.0) for o in [9, 6, 3, 0]]
        np.testing.assert_array_equal(short, want_s)
        np.testing.assert_array_equal(long, want_l)
        assert long[-1] == short[-1] == 100.0 + c  # newest = current frame


def test_default_long_window_is_t_minus_multiples_of_ten():
    h = HistoryStack()
    out = h._reset(TensorDict({}, [2]), td([1.0, 1.0]))
    for c in range(1, 95):
        out = h(td([1.0 + c, -1.0 - c]))
    assert out["sigma_short"].shape == (2, 5, 21) and out["sigma_long"].shape == (2, 10, 21)
    np.testing.assert_array_equal(window_values(out["sigma_long"])[0], [1.0 + 94 - 10 * j for j in range(9, -1, -1)])
    np.testing.assert_array_equal(window_values(out["sigma_short"])[1], [-1.0 - c for c in range(90, 95)])


@pytest.mark.parametrize("pad", ["zero", "first"])
def test_strided_long_window(pad):
    s, L = 3, 4
    h = HistoryStack(short_len=2, long_len=L, long_stride=s, pad=pad, long_mode="strided")
    out = h._reset(TensorDict({}, [1]), td([100.0]))
    for c in range(0, 20):
        if c > 0:
            out = h(td([100.0 + c]))
        want = expected_strided(c, s, L, pad, 100.0, f=lambda k: 100.0 + k)
        np.testing.assert_array_equal(window_values(out["sigma_long"])[0], want, err_msg=f"c={c}")


def test_flattening_and_several_keys():
    h = HistoryStack(in_keys=["a", "b"], out_keys=["a_s", "a_l", "b_s", "b_l"], short_len=2, long_len=2, long_stride=1)
    a = torch.arange(2 * 4 * 3, dtype=torch.float32).reshape(2, 4, 3)
    b = torch.randn(2, 5)
    data = TensorDict({"a": a, "b": b}, [2])
    out = h._reset(TensorDict({}, [2]), data.clone())
    out = h(TensorDict({"a": a + 1, "b": b + 1}, [2]))
    torch.testing.assert_close(out["a_s"][:, 0], a.reshape(2, 12))  # row-major flatten
    torch.testing.assert_close(out["a_s"][:, 1], (a + 1).reshape(2, 12))
    torch.testing.assert_close(out["b_l"], torch.stack([b, b + 1], 1))


def test_partial_reset_of_one_env_leaves_others_untouched():
    B = 3
    ref = HistoryStack(short_len=4, long_len=3, long_stride=2)
    got = HistoryStack(short_len=4, long_len=3, long_stride=2)
    ref._reset(TensorDict({}, [B]), td([0.0] * B))
    got._reset(TensorDict({}, [B]), td([0.0] * B))
    mask = torch.tensor([False, True, False])
    for c in range(1, 12):
        vals = [float(c), 10.0 * c, 100.0 * c]
        o_ref = ref(td(vals))
        o_got = got(td(vals))
        if c == 5:  # env 1 ends its episode at step 5 and restarts with the frame -7
            reset_vals = [float(c), -7.0, 100.0 * c]
            o_got = got._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [B]), td(reset_vals))
            np.testing.assert_array_equal(window_values(o_got["sigma_short"])[1], [0, 0, 0, -7.0])
            np.testing.assert_array_equal(window_values(o_got["sigma_long"])[1], [0, 0, -7.0])
        for key in ("sigma_short", "sigma_long"):
            assert torch.equal(o_got[key][~mask], o_ref[key][~mask])
        if c == 7:  # env 1's counter is 2: frames of counters -1 (pad), 0 (-7), 1, 2
            np.testing.assert_array_equal(window_values(o_got["sigma_short"])[1], [0.0, -7.0, 60.0, 70.0])
            np.testing.assert_array_equal(window_values(o_got["sigma_long"])[1], [0.0, -7.0, 70.0])
            np.testing.assert_array_equal(window_values(o_ref["sigma_short"])[1], [40.0, 50.0, 60.0, 70.0])
    # env 1 at step 11 (counter 6): the window is full again, the same frames as without the reset
    np.testing.assert_array_equal(window_values(o_got["sigma_short"])[1], [80.0, 90.0, 100.0, 110.0])
    np.testing.assert_array_equal(window_values(o_got["sigma_long"])[1], [70.0, 90.0, 110.0])
    got_first = HistoryStack(short_len=4, long_len=3, long_stride=2, pad="first")
    got_first._reset(TensorDict({}, [B]), td([0.0] * B))
    got_first(td([1.0, 1.0, 1.0]))
    o = got_first._reset(TensorDict({"_reset": mask}, [B]), td([1.0, -7.0, 1.0]))
    np.testing.assert_array_equal(window_values(o["sigma_short"])[1], [-7.0] * 4)
    np.testing.assert_array_equal(window_values(o["sigma_short"])[0], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("mode", ["sliding", "strided"])
def test_in_transformed_env_against_rollout_stream(mode):
    s, L, S = 2, 3, 4
    env = TransformedEnv(
        DummyPointCloudEnv(batch_size=(3,), episode_len=(4, 9), seed=5),
        Compose(SigmaPointTransform(seed=0),
                HistoryStack(short_len=S, long_len=L, long_stride=s, pad="first", long_mode=mode)),
    )
    check_env_specs(env)
    r = env.rollout(25, break_when_any_done=False)
    done = r["next", "done"].squeeze(-1).numpy()
    assert done.any()
    f = r["sigma_points"].reshape(3, 25, 21).numpy()
    short, long = r["sigma_short"].numpy(), r["sigma_long"].numpy()
    assert long.shape == (3, 25, L, 21) and short.shape == (3, 25, S, 21)
    for b in range(3):
        ep = []
        for t in range(25):
            if t > 0 and done[b, t - 1]:
                ep = []
            ep.append(f[b, t])
            c = len(ep) - 1
            pick = lambda k: ep[k] if k >= 0 else ep[0]  # noqa: E731  pad="first"
            np.testing.assert_array_equal(short[b, t], np.stack([pick(c - o) for o in range(S - 1, -1, -1)]))
            if mode == "sliding":
                want = np.stack([pick(c - s * j) for j in range(L - 1, -1, -1)])
            else:
                want = np.stack(expected_strided(c, s, L, "first", ep[0], f=pick))
            np.testing.assert_array_equal(long[b, t], want)


@requires_cuda
@pytest.mark.parametrize("mode", ["sliding", "strided"])
def test_cuda_matches_cpu_without_host_sync(mode):
    kw = dict(short_len=3, long_len=3, long_stride=2, long_mode=mode, pad="first")
    cpu, gpu = HistoryStack(**kw), HistoryStack(**kw)
    cpu._reset(TensorDict({}, [2]), td([0.0, 0.5]))
    gpu._reset(TensorDict({}, [2], device="cuda"), td([0.0, 0.5]).to("cuda"))
    mask = torch.tensor([True, False], device="cuda")
    with no_host_sync():
        outs = [gpu(td([float(c), c + 0.5]).to("cuda")) for c in range(1, 9)]
        gpu._reset(TensorDict({"_reset": mask}, [2], device="cuda"), td([9.0, 9.5]).to("cuda"))
    for c, o in zip(range(1, 9), outs):
        r = cpu(td([float(c), c + 0.5]))
        for key in ("sigma_short", "sigma_long"):
            assert torch.equal(o[key].cpu(), r[key])


def test_clone_does_not_share_state():
    h = HistoryStack(short_len=2, long_len=2, long_stride=1)
    h._reset(TensorDict({}, [1]), td([1.0]))
    c = h.clone()
    c._reset(TensorDict({}, [1]), td([5.0]))
    out = h(td([2.0]))
    np.testing.assert_array_equal(window_values(out["sigma_short"])[0], [1.0, 2.0])


@pytest.mark.parametrize("mode", ["sliding", "strided"])
def test_compiled_equals_eager_with_partial_resets(mode):
    # compile=True: history_step / history_reset through torch.compile give the eager windows
    # exactly (they only select and copy), and resets of 1, 2 or 3 of the worlds reuse the graphs
    from torch._dynamo.utils import counters

    kw = dict(short_len=3, long_len=3, long_stride=2, long_mode=mode, pad="first")
    eager, comp = HistoryStack(**kw), HistoryStack(**kw, compile=True)
    assert comp.compiled and not eager.compiled
    g = torch.Generator().manual_seed(0)
    first = torch.randn(4, 7, 3, generator=g)
    outs = [h._reset(TensorDict({}, [4]), TensorDict({"sigma_points": first.clone()}, [4])) for h in (eager, comp)]
    graphs = None
    for c in range(1, 16):
        x = TensorDict({"sigma_points": torch.randn(4, 7, 3, generator=g)}, [4])
        pair = [h(x.clone()) for h in (eager, comp)]
        if c % 4 == 0:  # a partial reset of c // 4 worlds
            mask = torch.arange(4) < c // 4
            r = TensorDict({"sigma_points": torch.randn(4, 7, 3, generator=g)}, [4])
            pair = [h._reset(TensorDict({"_reset": mask.unsqueeze(-1)}, [4]), r.clone()) for h in (eager, comp)]
            if graphs is None:
                graphs = counters["stats"]["unique_graphs"]
        for key in ("sigma_short", "sigma_long"):
            assert torch.equal(pair[1][key], pair[0][key]), (c, key)
    assert counters["stats"]["unique_graphs"] == graphs  # no recompile for another count
    comp.compiled = False
    assert not comp.compiled


def test_compiled_step_that_fails_warns_once_and_runs_eagerly():
    eager, comp = HistoryStack(short_len=2, long_len=2, long_stride=1), HistoryStack(short_len=2, long_len=2,
                                                                                   long_stride=1, compile=True)

    def broken(*args):
        raise RuntimeError("no backend")

    comp._step_fn.compiled = broken
    for h in (eager, comp):
        h._reset(TensorDict({}, [2]), td([1.0, 2.0]))
    with pytest.warns(UserWarning, match=r"HistoryStack\(compile=True\): the compiled step.*no backend"):
        got = comp(td([3.0, 4.0]))
    assert torch.equal(got["sigma_short"], eager(td([3.0, 4.0]))["sigma_short"])
    assert comp._step_fn.compiled is None  # eager from there on
