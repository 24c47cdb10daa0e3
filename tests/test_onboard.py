"""The onboard perception path: back-projection, rendered-mask Sigma Points, export, the runner."""

import json
import math

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from siglona.envs.robot import RobotConfig, cam_rotation_base_cv
from siglona.deploy.onboard import OnboardRunner, backproject, sigma_points_from_depth
from siglona.transforms import PinholeIntrinsics, compute_sigma_points, weighted_sigma_points

K = PinholeIntrinsics()


def _rays():
    v, u = np.meshgrid(np.arange(K.height), np.arange(K.width), indexing="ij")
    return (u - K.cx) / K.fx, (v - K.cy) / K.fy


def test_backprojection_of_a_known_plane():
    """Depth of the plane n . p = c rendered analytically; every back-projected point lies on it."""
    n, c = np.array([0.2, -0.1, 1.0]), 1.2
    rx, ry = _rays()
    depth = c / (n[0] * rx + n[1] * ry + n[2])
    mask = np.ones_like(depth, dtype=bool)
    mask[:10] = False
    pts, valid = backproject(torch.tensor(depth), torch.tensor(mask), K)
    p = pts[valid].double().numpy()
    np.testing.assert_allclose(p @ n, c, atol=1e-6)
    assert valid.sum() == mask.sum()


def test_backprojection_of_a_known_box():
    """A box of 0.2 x 0.1 m whose front face stands 0.8 m ahead: points span exactly its face."""
    rx, ry = _rays()
    z = 0.8
    x, y = rx * z, ry * z
    face = (np.abs(x - 0.05) <= 0.1) & (np.abs(y + 0.02) <= 0.05)
    depth = np.where(face, z, 5.0)  # background wall at 5 m
    pts, valid = backproject(torch.tensor(depth), torch.tensor(face), K)
    p = pts[valid].double().numpy()
    np.testing.assert_allclose(p[:, 2], z)
    # the extreme pixels lie within one pixel footprint (z / f) of the face's edges
    tol = z / K.fx
    assert abs(p[:, 0].min() - (-0.05)) < tol and abs(p[:, 0].max() - 0.15) < tol
    assert abs(p[:, 1].min() - (-0.07)) < tol and abs(p[:, 1].max() - 0.03) < tol
    # uniform-weight Sigma Points of a flat rectangle: centroid at its centre, main axis along x
    sigma, ok = sigma_points_from_depth(torch.tensor(depth, dtype=torch.float32), torch.tensor(face), K, alpha=1.0)
    assert ok
    np.testing.assert_allclose(sigma[0].numpy(), [0.05, -0.02, 0.8], atol=2e-3)
    a1 = (sigma[1] - sigma[0]).numpy()
    assert abs(a1[0]) > 0.9 * np.linalg.norm(a1)  # the long side
    np.testing.assert_allclose(np.linalg.norm(a1), 0.2 / math.sqrt(12), rtol=0.05)  # sqrt(var) of a uniform side


@pytest.mark.needs_go2
def test_rendered_mask_sigma_points_match_the_simulated_ones_with_weights():
    from siglona.envs.objects import make_object
    from siglona.eval.render import EgoSceneRenderer, gl_available

    ok, why = gl_available()
    if not ok:
        pytest.skip(why)
    rc = RobotConfig()
    cam = rc.camera
    intr = PinholeIntrinsics(cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)
    geo = make_object("sugar", num_points=20000)  # the scanned sugar box (SIGLONA_OBJECTS)
    r = EgoSceneRenderer(rc, geo)
    qpos = r.model.key_qpos[0].copy()
    qpos[2] = 0.30
    t_wc = qpos[:3] + np.array(cam.pos)
    R_wc = cam_rotation_base_cv(cam.pitch_deg)
    errs = {"weighted": [], "uniform": []}
    for k, (x, y, yaw) in enumerate([(0.9, 0.05, 0.0), (1.1, -0.15, 0.7), (0.8, 0.1, 1.9)]):
        rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        pos = np.array([x, y, geo.extents[2] / 2])
        depth, mask = r.render(qpos, pos, rot)
        assert mask.sum() > 200
        s_img, ok_img = sigma_points_from_depth(torch.tensor(depth), torch.tensor(mask), intr, alpha=1.0)
        pts_c = torch.tensor(((geo.points @ rot.T + pos) - t_wc) @ R_wc, dtype=torch.float32)
        nrm_c = torch.tensor((geo.normals @ rot.T) @ R_wc, dtype=torch.float32)
        s_w, ok_w, vis, _ = compute_sigma_points(pts_c, nrm_c, 1.0, intr)
        s_u, _ = weighted_sigma_points(pts_c, vis.float(), vis.sum(), 1.0)
        assert ok_img and ok_w
        errs["weighted"].append(float((s_w - s_img).norm(dim=-1).mean()))
        errs["uniform"].append(float((s_u - s_img).norm(dim=-1).mean()))
    r.close()
    print("mean Sigma Point distance to the rendered-depth ones (m):", json.dumps(errs))
    # the solid-angle weights close most of the gap between the uniform cloud and the camera's view
    assert max(errs["weighted"]) < 0.005
    assert np.mean(errs["uniform"]) > 2 * np.mean(errs["weighted"])


CONF = str(__import__("pathlib").Path(__file__).resolve().parents[1] / "conf")


def _siglona_cfg(extra=()):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["device=cpu", "env.num_envs=1", "task.base=ideal",
                                            "task.objects.variants=1", "perception=kf5hz", *extra])


def test_exported_actor_matches_eager_torchscript_and_onnx(tmp_path):
    from siglona.config import to_container
    from siglona.eval.table1 import policy_specs
    from siglona.deploy.export import export
    from siglona.modules import build_policy
    from siglona.checkpoint import save_checkpoint

    cfg = to_container(_siglona_cfg())
    obs, act = policy_specs(cfg)
    parts = build_policy(cfg["policy"], act, observation_spec=obs)
    with torch.no_grad():  # non-trivial normaliser statistics
        for p in parts.actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    state = {"actor": parts.actor.state_dict(), "critic": parts.critic.state_dict(), "iteration": 3,
             "meta": {"config": json.dumps(cfg), "commit": "test"}}
    save_checkpoint(tmp_path / "ckpt.pt", state)
    paths = export(tmp_path / "ckpt.pt", tmp_path / "out")
    g = torch.Generator().manual_seed(0)
    x = (torch.randn(5, 16, generator=g), torch.randn(5, 5, 21, generator=g), torch.randn(5, 10, 21, generator=g))
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict({"proprio": x[0], "sigma_short": x[1], "sigma_long": x[2]}, [5])
    parts.actor.eval()  # no dropout: the exported actor is the deployed (eval-mode) network
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        eager = parts.actor(td)["action"]
    extra = {"siglona.json": ""}
    ts = torch.jit.load(str(paths["torchscript"]), _extra_files=extra)
    torch.testing.assert_close(ts(*x), eager, atol=1e-5, rtol=0)
    meta = json.loads(extra["siglona.json"])
    assert [i["key"] for i in meta["inputs"]] == ["proprio", "sigma_short", "sigma_long"]
    assert meta["inputs"][1]["shape"] == [5, 21] and "OpenCV" in meta["inputs"][1]["layout"]
    ort = pytest.importorskip("onnxruntime")
    sess = ort.InferenceSession(str(paths["onnx"]))
    names = [i.name for i in sess.get_inputs()]
    out = sess.run(None, {n: t.numpy() for n, t in zip(names, x)})[0]
    np.testing.assert_allclose(out, eager.numpy(), atol=1e-5)


def test_runner_reproduces_the_transformed_env_actions():
    """Record an episode of the kf5hz pipeline env; the runner, fed the same measurements,
    odometry and proprioception, returns the same commands."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from siglona.config import to_container
    from siglona.modules import build_policy, export_actor
    from siglona.envs.pipeline import make_siglona_env

    cfg = _siglona_cfg(["perception.measurement.random_phase=false", "task.stagger_start=false"])  # one whole episode
    env = make_siglona_env(cfg, "cpu")
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    with torch.no_grad():
        for p in parts.actor.parameters():
            p.add_(0.05 * torch.randn_like(p))  # a policy that moves
    parts.actor.eval()
    base = env.base_env
    runner = OnboardRunner(export_actor(parts.actor), PinholeIntrinsics(), control_dt=base.dt,
                           max_delay=cfg.perception.measurement.latency)
    td = env.reset()
    delivered = 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for k in range(80):
            td = parts.actor(td)
            t = k * base.dt
            runner.odometry(td["T_world_cam"][0])
            if bool(td["sigma_meas_valid"][0]):
                age = int(td["sigma_meas_age"][0])
                runner.detection_sigma(td["sigma_meas"][0], True, t - age * base.dt)
                delivered += 1
            cmd = runner.step(td["proprio"][0], t)
            expect = torch.maximum(torch.minimum(td["action"][0], base.clip), -base.clip)
            torch.testing.assert_close(cmd, expect, atol=1e-5, rtol=0)
            step, td = env.step_and_maybe_reset(td)
            assert not bool(step["next", "done"].any())
    assert delivered >= 6  # 5 Hz detections did arrive
