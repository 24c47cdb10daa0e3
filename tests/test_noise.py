"""SigmaPointNoise (delay, drop, refresh, scale, rotation) and LowRateMeasurement."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from _dummy_env import DummyPointCloudEnv, no_host_sync, requires_cuda
from siglona.transforms import (
    BlindSpotDrift,
    HistoryStack,
    KFUpsample,
    LowRateMeasurement,
    SigmaPointNoise,
    SigmaPointTransform,
)

QUIET = dict(scale_std=0.0, rot_std=0.0, max_delay_s=0.0, drop_prob=0.0, refresh_steps=(1, 1))


def td(pts, valid=None):
    B = pts.shape[0]
    valid = torch.ones(B, dtype=torch.bool) if valid is None else valid
    return TensorDict({"sigma_points": pts, "sigma_valid": valid}, [B])


def run(t, frames, valids=None, resets=None):
    """Frames through ``t``: a full reset at step 0, a partial reset with the mask ``resets[s]``
    at the steps it names, a step otherwise."""
    outs = []
    for s, f in enumerate(frames):
        data = td(f.clone(), None if valids is None else valids[s])
        if s == 0:
            data = t._reset(TensorDict({}, [f.shape[0]]), data)
        elif resets and s in resets:
            data = t._reset(TensorDict({"_reset": resets[s][:, None]}, [f.shape[0]]), data)
        else:
            data = t(data)
        outs.append((data["sigma_points"].clone(), data["sigma_valid"].clone()))
    return outs


def sigma_like(E, gen):
    """Random 7-point sets symmetric about their centre (like real Sigma Points)."""
    mu = torch.randn(E, 1, 3, generator=gen)
    axes = 0.1 * torch.randn(E, 3, 3, generator=gen)
    return torch.cat([mu, mu + axes[:, :1], mu - axes[:, :1], mu + axes[:, 1:2], mu - axes[:, 1:2],
                      mu + axes[:, 2:], mu - axes[:, 2:]], 1)


def test_quiet_noise_is_identity():
    g = torch.Generator().manual_seed(0)
    frames = [torch.randn(5, 7, 3, generator=g) for _ in range(6)]
    for (out, _), f in zip(run(SigmaPointNoise(**QUIET), frames), frames):
        assert torch.equal(out, f)


def test_delay_returns_the_frame_of_k_steps_ago():
    E, steps = 3000, 8
    g = torch.Generator().manual_seed(1)
    frames = [torch.randn(E, 7, 3, generator=g) for _ in range(steps)]
    valids = [torch.rand(E, generator=g) < 0.7 for _ in range(steps)]
    t = SigmaPointNoise(**{**QUIET, "max_delay_s": 0.05}, seed=2)
    outs = run(t, frames, valids)
    k = t.delay_steps
    assert set(k.unique().tolist()) == {0, 1, 2}
    # k = nearest step of U(0, 50 ms) at 20 ms: P = 0.2, 0.4, 0.4
    freq = torch.bincount(k, minlength=3).float() / E
    np.testing.assert_allclose(freq.numpy(), [0.2, 0.4, 0.4], atol=0.03)
    for s in range(steps):
        src = torch.clamp(s - k, min=0)  # before k steps have passed: the reset frame
        want = torch.stack([frames[int(src[e])][e] for e in range(E)])
        want_v = torch.stack([valids[int(src[e])][e] for e in range(E)])
        assert torch.equal(outs[s][0], want) and torch.equal(outs[s][1], want_v)


def test_frame_drop_rate_and_hold():
    E, steps, p = 4000, 11, 0.05
    g = torch.Generator().manual_seed(3)
    frames = [torch.randn(E, 7, 3, generator=g) for _ in range(steps)]
    outs = run(SigmaPointNoise(**{**QUIET, "drop_prob": p}, seed=4), frames)
    dropped = 0
    for s in range(1, steps):
        fresh = (outs[s][0] == frames[s]).all(-1).all(-1)
        held = (outs[s][0] == outs[s - 1][0]).all(-1).all(-1)
        assert (fresh | held).all() and not (fresh & held).any()
        dropped += int(held.sum())
    rate = dropped / (E * (steps - 1))
    assert abs(rate - p) < 0.006


def test_refresh_every_one_to_two_steps():
    E, steps = 2000, 13
    g = torch.Generator().manual_seed(5)
    frames = [torch.randn(E, 7, 3, generator=g) for _ in range(steps)]
    outs = run(SigmaPointNoise(**{**QUIET, "refresh_steps": (2, 2)}), frames)
    for s in range(steps):
        src = s - (s % 2)  # updated at steps 2, 4, ... holds in between
        assert torch.equal(outs[s][0], frames[src])
    outs = run(SigmaPointNoise(**{**QUIET, "refresh_steps": (1, 2)}, seed=6), frames)
    gaps = []
    last = torch.zeros(E, dtype=torch.long)
    for s in range(1, steps):
        fresh = (outs[s][0] == frames[s]).all(-1).all(-1)
        held = (outs[s][0] == outs[s - 1][0]).all(-1).all(-1)
        assert (fresh | held).all()
        gaps.append((s - last)[fresh])
        last = torch.where(fresh, torch.full_like(last, s), last)
    gaps = torch.cat(gaps)
    assert set(gaps.unique().tolist()) == {1, 2}
    assert abs((gaps == 1).float().mean().item() - 0.5) < 0.03  # intervals drawn uniformly from {1, 2}


def noisy_about_centre(E, seed, **noise):
    """One noisy frame of E symmetric Sigma Point sets: ``(pts, out, centre)``; the noise must
    keep each set's centre."""
    pts = sigma_like(E, torch.Generator().manual_seed(seed))
    (out, _), = run(SigmaPointNoise(**{**QUIET, **noise}, seed=seed + 1), [pts])
    c = pts.mean(1, keepdim=True)
    torch.testing.assert_close(out.mean(1, keepdim=True), c, atol=1e-5, rtol=0)
    return pts, out, c


def test_scale_noise_statistics():
    pts, out, c = noisy_about_centre(8000, 7, scale_std=0.1)
    ratio = (out - c).norm(dim=-1)[:, 1:] / (pts - c).norm(dim=-1)[:, 1:]
    per_env = ratio[:, 0]
    torch.testing.assert_close(ratio, per_env[:, None].expand_as(ratio), atol=1e-4, rtol=1e-4)  # one scalar per env
    assert abs(per_env.mean().item() - 1.0) < 0.005 and abs(per_env.std().item() - 0.1) < 0.005
    # directions unchanged
    cos = torch.nn.functional.cosine_similarity(out - c, pts - c, dim=-1)[:, 1:]
    assert (cos > 0.9999).all()


def kabsch_rotvec(a, b):
    """Rotation vector of the best rotation mapping centred rows of ``a`` onto ``b`` (NumPy float64)."""
    H = a.T @ b
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def test_rotation_noise_statistics():
    E = 3000
    pts, out, c = noisy_about_centre(E, 9, rot_std=0.1)
    a = (pts - c).double().numpy()
    b = (out - c).double().numpy()
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), np.linalg.norm(a, axis=-1), atol=1e-5)  # rigid
    rv = np.stack([kabsch_rotvec(a[e], b[e]) for e in range(E)])
    assert np.abs(rv.mean(0)).max() < 0.006
    np.testing.assert_allclose(rv.std(0), 0.1, rtol=0.05)


def test_noise_per_episode_is_constant_and_redrawn_at_reset():
    E = 4
    g = torch.Generator().manual_seed(11)
    pts = sigma_like(E, g)
    t = SigmaPointNoise(**{**QUIET, "scale_std": 0.1, "rot_std": 0.1}, noise_per="episode", seed=12)
    outs = run(t, [pts] * 4)
    for out, _ in outs[1:]:
        assert torch.equal(out, outs[0][0])
    assert not torch.allclose(outs[0][0], pts)
    mask = torch.tensor([True, False, False, True])
    r = t._reset(TensorDict({"_reset": mask}, [E]), td(pts.clone()))["sigma_points"]
    assert torch.equal(r[~mask], outs[0][0][~mask]) and not torch.allclose(r[mask], outs[0][0][mask])
    # per-frame noise differs from step to step
    outs = run(SigmaPointNoise(**{**QUIET, "scale_std": 0.1}, seed=13), [pts] * 2)
    assert not torch.allclose(outs[0][0], outs[1][0])


@pytest.mark.parametrize("noise_per", ["frame", "episode"])
def test_compiled_step_equals_eager(noise_per):
    # compile=True: sigma_noise_step through torch.compile gives the eager outputs (same draws),
    # with delay, refresh intervals, drops and invalid frames all active
    E, steps = 6, 12
    g = torch.Generator().manual_seed(21)
    frames = [sigma_like(E, g) for _ in range(steps)]
    valids = [torch.rand(E, generator=g) > 0.3 for _ in range(steps)]
    kw = dict(noise_per=noise_per, max_delay_s=0.05, refresh_steps=(1, 3), drop_prob=0.2, seed=4)
    resets = {4: torch.tensor([True, False, True, False, False, True]), 9: torch.tensor([False] * 5 + [True])}
    eager = run(SigmaPointNoise(**kw), frames, valids, resets)
    tf = SigmaPointNoise(**kw, compile=True)
    assert tf.compiled and not SigmaPointNoise().compiled
    compiled = run(tf, frames, valids, resets)  # the partial resets through the compiled reset too
    assert any(not torch.equal(e[0], frames[s]) for s, e in enumerate(eager))  # the noise is on
    for (cp, cv), (ep, ev) in zip(compiled, eager):
        torch.testing.assert_close(cp, ep, rtol=1e-5, atol=1e-6)
        assert torch.equal(cv, ev)


def test_invalid_frames_are_not_noised():
    pts = torch.zeros(6, 7, 3)
    valid = torch.zeros(6, dtype=torch.bool)
    (out, v), = run(SigmaPointNoise(scale_std=0.1, rot_std=0.1, seed=0), [pts], [valid])
    assert torch.equal(out, pts) and not v.any()


# ---------------------------------------------------------------------------- LowRateMeasurement
def counting_frames(E, steps, valid_every=None):
    frames = [torch.full((E, 7, 3), float(s)) for s in range(steps)]
    valids = [torch.ones(E, dtype=torch.bool) if valid_every is None or s % valid_every else
              torch.zeros(E, dtype=torch.bool) for s in range(steps)]
    return frames, valids


def run_lowrate(t, frames, valids):
    outs = []
    for s, (f, v) in enumerate(zip(frames, valids)):
        data = td(f.clone(), v.clone())
        data = t._reset(TensorDict({}, [f.shape[0]]), data) if s == 0 else t(data)
        outs.append((data["sigma_meas"].clone(), data["sigma_meas_valid"].clone(), data["sigma_meas_age"].clone()))
    return outs


def test_low_rate_event_mode_timing():
    P, L = 10, 10  # 5 Hz, 200 ms at 50 Hz
    frames, valids = counting_frames(2, 45, valid_every=20)  # frames 0, 20, 40 are invalid
    outs = run_lowrate(LowRateMeasurement(period=P, latency=L), frames, valids)
    for c, (meas, ok, age) in enumerate(outs):
        arrives = c >= L and (c - L) % P == 0
        cap = c - L
        assert (age == L).all()
        if arrives:
            assert (meas == float(cap)).all()  # the frame captured latency steps ago
            assert bool(ok.all()) == (cap % 20 != 0)
        else:
            assert not ok.any() and (meas == 0).all()


def test_low_rate_hold_mode_and_random_phase():
    P, L = 4, 3
    E = 400
    frames, valids = counting_frames(E, 30)
    t = LowRateMeasurement(period=P, latency=L, hold=True, random_phase=True, seed=1)
    outs = run_lowrate(t, frames, valids)
    phase = t.phase
    assert set(phase.unique().tolist()) == set(range(P))
    for c, (meas, ok, age) in enumerate(outs):
        first = phase + L  # first delivery step of each env
        delivered = c >= first
        assert torch.equal(ok, delivered)
        # held measurement: the latest capture step phase + j P <= c - L
        cap = phase + torch.div(c - L - phase, P, rounding_mode="floor") * P
        want_age = torch.where(delivered, c - cap, torch.zeros_like(cap))
        assert torch.equal(age, want_age)
        assert torch.equal(meas[:, 0, 0], torch.where(delivered, cap.float(), torch.zeros(E)))
        assert (age <= L + P - 1).all()


def test_low_rate_partial_reset():
    P, L = 3, 2
    frames, valids = counting_frames(3, 12)
    t = LowRateMeasurement(period=P, latency=L)
    ref = LowRateMeasurement(period=P, latency=L)
    mask = torch.tensor([False, True, False])
    got_outs, ref_outs = [], []
    for s in range(12):
        d = td(frames[s].clone(), valids[s].clone())
        if s == 0:
            a = t._reset(TensorDict({}, [3]), d.clone())
            b = ref._reset(TensorDict({}, [3]), d.clone())
        else:
            a, b = t(d.clone()), ref(d.clone())
        if s == 4:
            f = frames[s].clone()
            f[1] = -1.0
            a = t._reset(TensorDict({"_reset": mask}, [3]), td(f, valids[s].clone()))
            assert not a["sigma_meas_valid"][1]
        got_outs.append(a)
        ref_outs.append(b)
    for a, b in zip(got_outs, ref_outs):
        for k in ("sigma_meas", "sigma_meas_valid", "sigma_meas_age"):
            assert torch.equal(a[k][~mask], b[k][~mask])
    # env 1 restarted at step 4 (counter 0 holds the frame -1): deliveries at counters 2, 5, ...
    assert got_outs[6]["sigma_meas_valid"][1] and got_outs[6]["sigma_meas"][1].eq(-1.0).all()
    assert got_outs[9]["sigma_meas_valid"][1] and got_outs[9]["sigma_meas"][1].eq(7.0).all()
    assert not got_outs[8]["sigma_meas_valid"][1]


# ---------------------------------------------------------------------------- inside envs
@pytest.mark.parametrize("hold", [False, True])
def test_noise_and_low_rate_in_transformed_env(hold):
    chain = [SigmaPointTransform(seed=0), SigmaPointNoise(seed=1), BlindSpotDrift(seed=2)]
    if hold:
        chain.append(LowRateMeasurement(period=3, latency=2, hold=True,
                                        out_keys=("sigma_points", "sigma_valid", "sigma_age"), seed=3))
    else:
        chain += [LowRateMeasurement(period=3, latency=2, seed=3), KFUpsample(max_delay=2)]
    chain.append(HistoryStack(short_len=3, long_len=3, long_stride=2))
    env = TransformedEnv(DummyPointCloudEnv(batch_size=(4,), episode_len=(3, 7), seed=6), Compose(*chain))
    check_env_specs(env)
    r = env.rollout(20, break_when_any_done=False)
    assert r["next", "done"].any()
    assert torch.isfinite(r["sigma_short"]).all() and torch.isfinite(r["sigma_long"]).all()
    if hold:
        assert (r["sigma_age"] <= 2 + 3 - 1).all()


@requires_cuda
def test_cuda_without_host_sync():
    E, steps = 64, 12
    g = torch.Generator().manual_seed(14)
    frames = [sigma_like(E, g) for _ in range(steps)]
    valids = [torch.rand(E, generator=g) < 0.8 for _ in range(steps)]
    ref = run(SigmaPointNoise(**{**QUIET, "refresh_steps": (2, 2)}), frames, valids)
    ref_lr = run_lowrate(LowRateMeasurement(period=3, latency=2), frames, valids)
    transforms = [SigmaPointNoise(**{**QUIET, "refresh_steps": (2, 2)}), SigmaPointNoise(seed=3),
                  SigmaPointNoise(noise_per="episode"), LowRateMeasurement(period=3, latency=2),
                  LowRateMeasurement(period=3, latency=2, hold=True, random_phase=True)]
    for i, t in enumerate(transforms):
        t._reset(TensorDict({}, [E], device="cuda"), td(frames[0], valids[0]).to("cuda"))
        outs = [None]
        with no_host_sync():
            for s in range(1, steps):
                outs.append(t(td(frames[s], valids[s]).to("cuda")))
            mask = (torch.arange(E, device="cuda") % 3) == 0
            t._reset(TensorDict({"_reset": mask}, [E], device="cuda"), td(frames[0], valids[0]).to("cuda"))
        for s in range(1, steps):
            if i == 0:
                assert torch.equal(outs[s]["sigma_points"].cpu(), ref[s][0])
            if i == 3:
                assert torch.equal(outs[s]["sigma_meas"].cpu(), ref_lr[s][0])
                assert torch.equal(outs[s]["sigma_meas_valid"].cpu(), ref_lr[s][1])


@requires_cuda
def test_full_chain_on_cuda_env():
    env = TransformedEnv(
        DummyPointCloudEnv(batch_size=(8,), episode_len=(3, 7), seed=6, device="cuda"),
        Compose(SigmaPointTransform(seed=0), SigmaPointNoise(seed=1), BlindSpotDrift(seed=2),
                LowRateMeasurement(in_keys=("sigma_points", "sigma_valid"), seed=3, period=3, latency=2),
                KFUpsample(out_keys=("sigma_kf", "sigma_cov"), max_delay=2),
                HistoryStack(in_keys=("sigma_points", "sigma_kf"),
                             out_keys=("s_short", "s_long", "kf_short", "kf_long"))),
    )
    check_env_specs(env)
    r = env.rollout(20, break_when_any_done=False)
    assert r["s_long"].device.type == "cuda" and torch.isfinite(r["kf_long"]).all()
