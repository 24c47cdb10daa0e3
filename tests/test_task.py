"""SigLoMa task geometry, success / failure, reward terms and the Active Sampling Curriculum,
against closed-form cases written from FACTS.md."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from siglona.envs import rewards as R
from siglona.envs.curriculum import (INIT_NEAR, INIT_REPLAY, INIT_UNIFORM, ActiveSamplingCurriculum,
                                     ASCConfig, asc_probabilities)
from siglona.envs.task import (TASK_LONG, TASK_RELEASE, TASK_SHORT, TaskGeometryConfig, is_failure,
                               is_success, optimal_pose, path_distance, pose_errors, task_type,
                               weighted_errors)

CFG = TaskGeometryConfig()


def _rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _expected_pitch(z):
    # z_b - (0.41 sin t + 0.07 cos t) = z  at z_b = 0.28, solved numerically (bisection)
    lo, hi = -1.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if 0.28 - (0.41 * math.sin(mid) + 0.07 * math.cos(mid)) > z:
            lo = mid
        else:
            hi = mid
    return min(max(lo, -math.pi / 6), math.pi / 6)


def test_task_types_from_geometry():
    ext = torch.tensor([[0.05, 0.18, 0.05], [0.06, 0.06, 0.06], [0.2, 0.3, 0.15]])
    cont = torch.tensor([False, False, True])
    assert task_type(ext, cont, 0.12).tolist() == [TASK_LONG, TASK_SHORT, TASK_RELEASE]


def test_long_cuboid_pose_closed_form():
    """A 0.05 x 0.18 x 0.05 cuboid lying with its long axis along world y, 2 m ahead:
    approach along +x (orthogonal to the long axis, facing the robot at the origin)."""
    c = torch.tensor([[2.0, 0.3, 0.025]])
    ext = torch.tensor([[0.05, 0.18, 0.05]])
    tgt = optimal_pose(c, torch.eye(3)[None], ext, torch.tensor([TASK_LONG]), torch.zeros(1, 2), CFG)
    np.testing.assert_allclose(tgt.u[0], [1.0, 0.0, 0.0], atol=1e-6)
    # stand-off: half-width 0.025 along x plus the 0.07 long-axis offset
    np.testing.assert_allclose(tgt.p_opt[0], [2.0 - 0.025 - 0.07, 0.3, 0.025], atol=1e-6)
    np.testing.assert_allclose(tgt.p_hint[0], [2.0 - 0.095 - 0.4, 0.3, 0.025], atol=1e-6)
    assert tgt.yaw[0] == pytest.approx(0.0, abs=1e-6)
    assert tgt.pitch[0] == pytest.approx(_expected_pitch(0.025), abs=1e-4)
    # rotated by 90 degrees (long axis along x): the approach turns to +-y, towards the robot side
    c2 = torch.tensor([[2.0, 0.5, 0.025]])
    tgt2 = optimal_pose(c2, _rz(math.pi / 2)[None], ext, torch.tensor([TASK_LONG]), torch.zeros(1, 2), CFG)
    np.testing.assert_allclose(tgt2.u[0], [0.0, 1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(tgt2.p_opt[0], [2.0, 0.5 - 0.025 - 0.07, 0.025], atol=1e-6)


def test_sphere_pose_closed_form():
    """A sphere (short task): approach along the line from the robot's start, offset 0.05."""
    r = 0.03
    c = torch.tensor([[1.5, 1.5, r]])
    ext = torch.full((1, 3), 2 * r)
    tgt = optimal_pose(c, torch.eye(3)[None], ext, torch.tensor([TASK_SHORT]), torch.zeros(1, 2), CFG)
    u = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    np.testing.assert_allclose(tgt.u[0], u, atol=1e-6)
    # support of the axis-aligned box of the sphere along the diagonal: r (|ux| + |uy|) = r sqrt 2
    h = r * math.sqrt(2)
    np.testing.assert_allclose(tgt.p_opt[0], np.array([1.5, 1.5, r]) - (h + 0.05) * u, atol=1e-6)
    assert tgt.yaw[0] == pytest.approx(math.pi / 4, abs=1e-6)


def test_box_release_pose_closed_form():
    c = torch.tensor([[2.0, 0.0, 0.075]])
    ext = torch.tensor([[0.2, 0.3, 0.15]])
    tgt = optimal_pose(c, torch.eye(3)[None], ext, torch.tensor([TASK_RELEASE]), torch.zeros(1, 2), CFG)
    np.testing.assert_allclose(tgt.p_opt[0], [2.0 - 0.1 - 0.10, 0.0, 0.15 + 0.05], atol=1e-6)
    assert tgt.pitch[0] == 0.0


def _err(dx=0.0, dy=0.0, dyaw=0.0, dpitch=0.0):
    return {"dp": torch.tensor([[dx, dy, 0.0]]), "droll": torch.zeros(1),
            "dpitch": torch.tensor([dpitch]), "dyaw": torch.tensor([dyaw])}


@pytest.mark.parametrize("name,bound", [("dx", 0.05), ("dy", 0.03), ("dyaw", 0.10), ("dpitch", 0.15)])
def test_success_bounds(name, bound):
    assert is_success(_err(**{name: 0.999 * bound}), CFG).item()
    assert not is_success(_err(**{name: 1.001 * bound}), CFG).item()
    assert not is_success(_err(**{name: -1.001 * bound}), CFG).item()


@pytest.mark.parametrize("name,bound", [("dx", 0.10), ("dy", 0.10), ("dyaw", 0.20), ("dpitch", 0.20)])
def test_failure_bounds(name, bound):
    assert not is_failure(_err(**{name: 0.999 * bound}), CFG).item()
    assert is_failure(_err(**{name: 1.001 * bound}), CFG).item()


def test_pose_errors_in_target_frame_and_weights():
    tgt = optimal_pose(torch.tensor([[0.0, 2.0, 0.025]]), torch.eye(3)[None], torch.tensor([[0.05, 0.05, 0.05]]),
                       torch.tensor([TASK_SHORT]), torch.zeros(1, 2), CFG)  # approach along +y
    ee = tgt.p_opt + torch.tensor([[0.02, -0.03, 0.1]])  # world offsets
    err = pose_errors(ee, tgt.yaw + 0.05, tgt.pitch - 0.1, torch.tensor([0.2]), tgt)
    # target frame x = world +y, y = world -x
    np.testing.assert_allclose(err["dp"][0], [-0.03, -0.02, 0.1], atol=1e-6)
    e_pos, e_rot = weighted_errors(err, CFG)
    assert e_pos.item() == pytest.approx(math.sqrt(2 * 0.03**2 + 0.02**2 + 0.1 * 0.1**2), rel=1e-5)
    assert e_rot.item() == pytest.approx(math.sqrt(0.5 * 0.1**2 + 0.05**2), rel=1e-5)  # roll weight 0


def test_path_distance():
    tgt = SimpleNamespace(p_hint=torch.tensor([[0.0, 0.0, 0.0]]), p_opt=torch.tensor([[1.0, 0.0, 0.0]]))
    pts = torch.tensor([[0.5, 0.3, 0.2], [-0.3, 0.4, 0.0], [1.6, -0.8, 0.0]])
    d = path_distance(pts, SimpleNamespace(p_hint=tgt.p_hint.expand(3, 3), p_opt=tgt.p_opt.expand(3, 3)))
    np.testing.assert_allclose(d, [0.3, 0.5, 1.0], atol=1e-6)


def _state(**kw):
    n = 2
    s = {"e_pos": torch.zeros(n), "e_rot": torch.zeros(n), "d_path": torch.zeros(n),
         "success": torch.zeros(n, dtype=torch.bool), "v_base": torch.zeros(n, 2),
         "out_of_fov": torch.zeros(n, dtype=torch.bool), "gravity_b": torch.tensor([[0, 0, -1.0]] * n),
         "ang_vel_b": torch.zeros(n, 3), "action": torch.zeros(n, 4), "last_action": torch.zeros(n, 4),
         "action_clipped": torch.zeros(n, 4)}
    s.update(kw)
    return s


P = SimpleNamespace(sigma=0.04, k=1.0, use_hint=True)


def test_reward_terms_on_constructed_states():
    E = lambda x: math.exp(-x**2 / 0.04)  # noqa: E731
    s = _state(e_pos=torch.tensor([0.0, 0.1]), e_rot=torch.tensor([0.0, 0.2]), d_path=torch.tensor([0.0, 0.3]))
    np.testing.assert_allclose(R.r_hint(s, P), [2.0, E(0.3) * E(0.2) * (1 + E(0.1))], rtol=1e-6)
    nohint = SimpleNamespace(sigma=0.04, k=1.0, use_hint=False)
    np.testing.assert_allclose(R.r_hint(s, nohint), [2.0, E(0.2) * (1 + E(0.1))], rtol=1e-6)
    s = _state(success=torch.tensor([True, False]), e_pos=torch.tensor([0.05, 0.0]),
               v_base=torch.tensor([[0.1, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(R.r_opt(s, P), [E(0.05) * E(0.1), 0.0], rtol=1e-6)
    s = _state(out_of_fov=torch.tensor([True, False]))
    assert R.r_miss(s, P).tolist() == [1.0, 0.0]
    s = _state(gravity_b=torch.tensor([[0.0, 0.3, -0.95], [0.1, 0.0, -0.99]]))
    np.testing.assert_allclose(R.r_roll(s, P), [0.09, 0.0], rtol=1e-6)
    s = _state(ang_vel_b=torch.tensor([[0.1, 0.2, 5.0], [0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(R.r_ang(s, P), [0.05, 0.0], rtol=1e-6)
    s = _state(action=torch.tensor([[1.0, 0, 0, 0], [0, 0, 0, 0.5]]), last_action=torch.tensor([[0.5, 0, 0, 0], [0, 0, 0, 0]]))
    np.testing.assert_allclose(R.r_smooth(s, P), [0.25, 0.25], rtol=1e-6)
    s = _state(action=torch.tensor([[0.7, 0, 0, 0], [0.2, 0, 0, 0]]),
               action_clipped=torch.tensor([[0.5, 0, 0, 0], [0.2, 0, 0, 0]]))
    np.testing.assert_allclose(R.r_limit(s, P), [0.04, 0.0], rtol=1e-5)


@pytest.mark.parametrize("rho", [0.0, 0.5, 1.0])
def test_asc_probabilities_formula(rho):
    cfg = ASCConfig()
    p_near, p_fail = asc_probabilities(rho, cfg)
    assert p_near.item() == pytest.approx(0.1 + (0.8 - 0.1) * math.exp(-5 * rho), rel=1e-6)
    assert p_fail.item() == pytest.approx(0.5 + (0.2 - 0.5) * math.exp(-5 * rho), rel=1e-6)


def test_asc_rho_and_mode_frequencies():
    cfg = ASCConfig(success_ema=1.0)
    asc = ActiveSamplingCurriculum(cfg, state_dim=3, device="cpu")
    done = torch.ones(10, dtype=torch.bool)
    asc.record(done, torch.arange(10) < 1, torch.zeros(10, dtype=torch.bool), torch.zeros(10, 3))
    assert asc.success_rate.item() == pytest.approx(0.1)
    assert asc.rho.item() == pytest.approx(0.1 / 0.15)
    g = torch.Generator().manual_seed(0)
    modes = asc.sample_modes(200_000, g)
    p_near, _ = asc.probabilities()
    assert (modes == INIT_NEAR).float().mean().item() == pytest.approx(p_near.item(), abs=0.005)
    assert not (modes == INIT_REPLAY).any()  # nothing stored yet: no replay
    off = ActiveSamplingCurriculum(ASCConfig(enabled=False), 3, "cpu")
    assert (off.sample_modes(100, g) == INIT_UNIFORM).all()


def test_failed_start_comes_back_through_replay():
    asc = ActiveSamplingCurriculum(ASCConfig(replay_size=4), state_dim=3, device="cpu")
    starts = torch.arange(15, dtype=torch.float32).view(5, 3)
    done = torch.tensor([True, True, False, True, True])
    failed = torch.tensor([True, False, True, True, False])  # env 2 failed but is not done
    asc.record(done, torch.zeros(5, dtype=torch.bool), failed, starts)
    assert asc.count.item() == 2
    g = torch.Generator().manual_seed(1)
    replayed = asc.sample_replay(1000, g)
    rows = {tuple(r.tolist()) for r in replayed}
    assert rows == {tuple(starts[0].tolist()), tuple(starts[3].tolist())}
    # the ring buffer keeps the newest replay_size failures
    for k in range(3):
        asc.record(torch.ones(5, dtype=torch.bool), torch.zeros(5, dtype=torch.bool),
                   torch.ones(5, dtype=torch.bool), starts + 100 * (k + 1))
    newest = {tuple(r.tolist()) for r in asc.store}
    assert newest == {tuple((starts[i] + 300).tolist()) for i in range(1, 5)}
