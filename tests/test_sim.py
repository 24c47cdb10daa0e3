"""WarpSim on Warp's CPU device against MuJoCo's C engine."""

import contextlib

import mujoco
import numpy as np
import pytest
import torch

from siglona.envs.go2 import restitution_to_damping_ratio
from siglona.envs.robot import FOOT_GEOMS, JOINT_NAMES, RobotConfig, build_go2_model
from siglona.envs.sim import SimConfig, WarpSim

pytestmark = pytest.mark.needs_go2


@pytest.fixture(scope="module")
def converged_model():
    # A converged solver makes both engines solve the same problem to float32 precision.
    m = build_go2_model(RobotConfig())
    m.opt.iterations, m.opt.ls_iterations, m.opt.tolerance = 50, 50, 1e-10
    return m


@pytest.fixture(scope="module")
def sim(converged_model):
    return WarpSim(converged_model, SimConfig(nworld=3, device="cpu", decimation=4))


def _controls(m, k):
    return np.asarray(m.key_ctrl[0]) + 0.3 * np.sin(0.1 * k + np.arange(12))


def test_model_edits():
    m = build_go2_model(RobotConfig())
    assert m.opt.timestep == pytest.approx(0.005)
    # actuators in joint order with kp 30, kd 0.75 and the model's 24 Nm limits
    for i, name in enumerate(JOINT_NAMES):
        assert m.actuator_trnid[i, 0] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
    np.testing.assert_allclose(m.actuator_gainprm[:, 0], 30.0)
    np.testing.assert_allclose(m.actuator_biasprm[:, 1:3], np.tile([-30.0, -0.75], (12, 1)))
    np.testing.assert_allclose(m.actuator_forcerange, np.tile([-24.0, 24.0], (12, 1)))
    # gripper centre and camera pose of the facts sheet
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "gripper_center")
    np.testing.assert_allclose(m.site_pos[site], [0.41, 0.0, -0.07])
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "ego")
    np.testing.assert_allclose(m.cam_pos[cam], [0.305, 0.017, 0.128])
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, m.cam_quat[cam])
    forward = -R.reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
    np.testing.assert_allclose(forward, [np.cos(np.radians(33)), 0, -np.sin(np.radians(33))], atol=1e-9)
    # no visual meshes for training; robot geoms never collide with each other
    assert m.nmesh == 0
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    robot = [g for g in range(m.ngeom) if g != floor and m.geom_conaffinity[g]]
    assert all(m.geom_contype[g] == 0 for g in robot)


def test_warp_cpu_matches_mujoco_c(converged_model, sim):
    m = converged_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    sim.reset(torch.ones(3, dtype=torch.bool), sim.init_qpos.expand(3, -1), torch.zeros(3, m.nv),
              sim.init_ctrl.expand(3, -1))
    worst = 0.0
    for k in range(100):
        ctrl = _controls(m, k)
        sim.ctrl.copy_(torch.tensor(ctrl, dtype=torch.float32).expand(3, 12))
        d.ctrl[:] = ctrl
        sim.step()
        for _ in range(4):
            mujoco.mj_step(m, d)
        worst = max(worst, float(np.abs(sim.qpos.numpy() - d.qpos).max()))
    assert worst < 1e-3, worst
    # and the robot did move: the comparison is not between two resting states
    assert np.abs(d.qpos[7:] - m.key_qpos[0, 7:]).max() > 0.1


def test_masked_reset_and_divergence(sim):
    sim.qvel[1, 0] = float("nan")
    bad = sim.diverged()
    assert bad.tolist() == [False, True, False]
    before = sim.qpos.clone()
    qpos = sim.init_qpos.expand(3, -1).clone()
    qpos[:, 0] = 5.0
    sim.reset(torch.tensor([False, True, False]), qpos, torch.zeros(3, sim.mjm.nv))
    assert torch.equal(sim.qpos[0], before[0]) and torch.equal(sim.qpos[2], before[2])
    assert sim.qpos[1, 0] == 5.0 and not sim.diverged().any()


def test_overflow_flags_the_worlds_whose_constraint_rows_exceed_njmax(converged_model):
    """MuJoCo's C engine gives the constraint rows of a control step of the Go2 standing on the
    floor; a sim with room for fewer flags every world, one with room for them all flags none,
    and each read clears the flags."""
    m = converged_model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    for _ in range(200):  # from the keyframe's pose onto the floor
        mujoco.mj_step(m, d)
    qpos, qvel, ctrl = (torch.tensor(np.array(x), dtype=torch.float32).expand(2, -1) for x in (d.qpos, d.qvel, d.ctrl))
    rows = []
    for _ in range(4):
        mujoco.mj_step(m, d)
        rows.append(d.nefc)
    assert min(rows) > 4, rows  # the feet touch the floor: there are rows to drop
    for njmax, expected in ((min(rows) - 1, True), (max(rows), False)):
        sim = WarpSim(m, SimConfig(nworld=2, device="cpu", decimation=4, njmax=njmax))
        sim.m.opt.warn_overflow = 0  # the flags are set all the same; the test needs no print
        sim.reset(torch.ones(2, dtype=torch.bool), qpos, qvel, ctrl)
        sim.overflowed()
        sim.step()
        assert sim.overflowed().tolist() == [expected, expected], (njmax, rows)
        assert not sim.overflowed().any()


def test_per_world_friction_matches_mujoco_c(converged_model):
    """World 1 gets another friction; each world must match a C model with that friction."""
    m = converged_model
    sim = WarpSim(m, SimConfig(nworld=2, device="cpu", decimation=4))
    mu = torch.tensor([1.0, 0.05])
    fr = sim.default_model_fields["geom_friction"].clone()
    fr[:, :, 0] = mu.unsqueeze(-1)
    sim.randomize(torch.ones(2, dtype=torch.bool), geom_friction=fr)
    init = sim.init_qpos.expand(2, -1).clone()
    init[:, 2] = 0.30
    qvel = torch.zeros(2, m.nv)
    qvel[:, 0] = 1.0  # sliding start
    sim.reset(torch.ones(2, dtype=torch.bool), init, qvel, sim.init_ctrl.expand(2, -1))
    finals = []
    for w in range(2):
        mc = build_go2_model(RobotConfig())
        mc.opt.iterations, mc.opt.ls_iterations, mc.opt.tolerance = 50, 50, 1e-10
        mc.geom_friction[:, 0] = float(mu[w])
        d = mujoco.MjData(mc)
        mujoco.mj_resetDataKeyframe(mc, d, 0)
        d.qpos[:] = init[w].numpy()
        d.qvel[:] = qvel[w].numpy()
        for _ in range(40 * 4):
            mujoco.mj_step(mc, d)
        finals.append(d.qpos.copy())
    for _ in range(40):
        sim.step()
    np.testing.assert_allclose(sim.qpos.numpy(), np.stack(finals), atol=2e-3)
    assert abs(finals[0][0] - finals[1][0]) > 0.05  # friction made a difference


def test_contacts_match_mujoco_c(converged_model, sim):
    m = converged_model
    feet = torch.tensor([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in FOOT_GEOMS])
    qpos = sim.init_qpos.expand(3, -1).clone()
    qpos[:, 2] = torch.tensor([0.42, 2.0, 0.42])  # world 1 is still in the air after 0.5 s
    sim.reset(torch.ones(3, dtype=torch.bool), qpos, torch.zeros(3, m.nv), sim.init_ctrl.expand(3, -1))
    for _ in range(25):
        sim.step()
    assert not sim.diverged().any()
    sim.forward()  # contacts of the current state, as mj_forward computes them below
    flags = sim.geom_contacts(feet)
    for w in range(3):
        d = mujoco.MjData(m)
        d.qpos[:] = sim.qpos[w].numpy()
        d.qvel[:] = sim.qvel[w].numpy()
        mujoco.mj_forward(m, d)
        touching = {int(g) for c in d.contact[: d.ncon] for g in (c.geom1, c.geom2)}
        expect = [int(g) in touching for g in feet]
        assert flags[w].tolist() == expect, (w, flags[w], expect)
    assert flags[0].all() and not flags[1].any()


def test_contact_table_matches_a_numpy_reference():
    """contact_table against a NumPy loop over the slots: used slots (below nacon)
    within the margin mark both geoms of their world; unused slots hold world 0, geom 0, dist 0, as
    MuJoCo Warp leaves them (seen on a CPU sim: every slot past nacon), and mark nothing."""
    from siglona.envs.sim import contact_table

    rng = np.random.default_rng(0)
    nworld, ngeom, n, nacon = 5, 7, 40, 23
    geom = rng.integers(0, ngeom, size=(n, 2))
    world = rng.integers(0, nworld, size=n)
    dist = rng.uniform(-0.01, 0.004, size=n)
    geom[nacon:], world[nacon:], dist[nacon:] = 0, 0, 0.0
    expect = np.zeros((nworld, ngeom), dtype=bool)
    for i in range(nacon):
        if dist[i] < 1e-3:
            expect[world[i], geom[i, 0]] = expect[world[i], geom[i, 1]] = True
    got = contact_table(torch.from_numpy(geom).int(), torch.from_numpy(world).int(),
                        torch.from_numpy(dist).float(), torch.tensor(nacon, dtype=torch.int32), nworld, ngeom)
    assert got.dtype == torch.bool and got.shape == (nworld, ngeom)
    np.testing.assert_array_equal(got.numpy(), expect)
    assert expect.sum() > 5 and (dist[:nacon] >= 1e-3).any()  # both kinds of used slot occur


def test_restitution_mapping():
    e = torch.tensor([0.0, 0.1, 0.5, 0.9])
    zeta = restitution_to_damping_ratio(e)
    # closed form: a damped oscillator returns with e = exp(-zeta pi / sqrt(1 - zeta^2))
    back = torch.exp(-zeta * np.pi / torch.sqrt(1 - zeta**2))
    np.testing.assert_allclose(back[1:].numpy(), e[1:].numpy(), rtol=1e-5)
    assert zeta[0] == 1.0 and (zeta[1:] < 1).all()


def test_parallel_compile_leaves_the_state_alone(converged_model, sim):
    # The parallel pre-compile runs the pipeline stages on throw-away data; the sim it belongs to
    # must start from, and step to, exactly what a serially compiled sim gives.
    par = WarpSim(converged_model, SimConfig(nworld=3, device="cpu", decimation=4, compile_workers=2))
    sim.reset(torch.ones(3, dtype=torch.bool), sim.init_qpos.expand(3, -1).clone(),
              torch.zeros_like(sim.qvel), sim.init_ctrl.expand(3, -1).clone())
    torch.testing.assert_close(par.qpos, sim.qpos, rtol=0, atol=0)
    for k in range(5):
        ctrl = torch.as_tensor(_controls(converged_model, k), dtype=torch.float32)
        for s in (par, sim):
            s.ctrl.copy_(ctrl.expand(3, -1))
            s.step()
    torch.testing.assert_close(par.qpos, sim.qpos, rtol=0, atol=0)
    torch.testing.assert_close(par.qvel, sim.qvel, rtol=0, atol=0)


def test_compile_workers_validated():
    with pytest.raises(ValueError, match="compile_workers"):
        SimConfig(compile_workers=-2)


def test_kernel_launches_step_as_the_sims_own_solver_loop(converged_model, sim):
    """``WarpSim.kernel_launches`` (what a torch CUDA graph records, and what the graphed
    collector's last warm-up batch runs) steps with the solver's plain loop: 50 iterations whose
    kernels skip converged worlds must land where the conditional loop, which stops at
    convergence, lands. The flags are back afterwards, also after an error."""
    m = converged_model
    ctrl = torch.tensor(_controls(m, 3), dtype=torch.float32).expand(3, -1)
    qpos = sim.init_qpos.expand(3, -1).clone()
    qpos[:, 2] += torch.tensor([0.0, 0.03, 0.06])  # the worlds fall onto their feet differently
    every = torch.ones(3, dtype=torch.bool)
    conditional = sim.m.opt.graph_conditional

    def steps(kernels):
        sim.reset(every, qpos, torch.zeros_like(sim.qvel), ctrl)
        with WarpSim.kernel_launches([sim]) if kernels else contextlib.nullcontext():
            assert sim._external is kernels and sim.m.opt.graph_conditional == (conditional and not kernels)
            for _ in range(6):
                sim.step()
        return sim.qpos.clone(), sim.qvel.clone()

    (q0, v0), (q1, v1) = steps(False), steps(True)
    assert float((q0 - qpos).abs().max()) > 1e-3  # the worlds moved
    np.testing.assert_allclose(q1.numpy(), q0.numpy(), atol=1e-5)
    np.testing.assert_allclose(v1.numpy(), v0.numpy(), atol=1e-3)
    with pytest.raises(RuntimeError, match="inside"):
        with WarpSim.kernel_launches([sim, sim]):
            raise RuntimeError("inside")
    assert sim._external is False and sim.m.opt.graph_conditional == conditional


def test_cuda_work_is_bound_to_torchs_current_stream_from_the_first_call(monkeypatch):
    """``WarpSim._stream`` makes Warp's current stream the wrapper of torch's current stream. A
    torch stream compares unequal to nothing with None (``stream != None`` is False), so a check
    ``current != self._torch_stream`` alone never bound the first stream and every launch went
    to Warp's own stream, unordered with a torch side stream. This runs the method on a CPU
    machine with torch's generic stream type standing in for a CUDA stream (the same C
    comparison) and records which stream Warp is asked to make current."""
    import types

    import siglona.envs.sim as S

    first, other = torch.Stream(device="cpu"), torch.Stream(stream_id=3, device_index=-1, device_type=0)
    assert not (first != None)  # noqa: E711 - the comparison the bug came from
    current = [first]
    monkeypatch.setattr(torch.cuda, "current_stream", lambda device=None: current[0])
    monkeypatch.setattr(S, "_warp_stream", lambda ts: ("wrapper", ts.stream_id))
    monkeypatch.setattr(S.wp, "ScopedStream", lambda stream, sync_enter=True: stream)
    fake = types.SimpleNamespace(wp_device=types.SimpleNamespace(is_cuda=True), device="cuda:0",
                                 _torch_stream=None, _wp_stream=None)
    fake._bind_stream = types.MethodType(S.WarpSim._bind_stream, fake)
    assert S.WarpSim._stream(fake) == ("wrapper", 0)  # the first call binds torch's stream
    assert S.WarpSim._stream(fake) == ("wrapper", 0)
    current[0] = other  # torch's current stream changes (a side stream): Warp follows
    assert S.WarpSim._stream(fake) == ("wrapper", 3)
    current[0] = first
    assert S.WarpSim._stream(fake) == ("wrapper", 0)
