"""``python -m siglona.play``: the headless video, the sanity agents, the viewer's geometry."""

import numpy as np
import pytest
import torch
from torchrl.data import Bounded

from siglona.play import main, make_agent


def _read_mp4(path):
    import imageio.v2 as imageio

    with imageio.get_reader(str(path), format="FFMPEG") as r:
        return np.stack([f for f in r]), r.get_meta_data()["fps"]


@pytest.mark.needs_go2
def test_video_of_the_shipped_policy(tmp_path, capsys):
    from siglona.eval.render import gl_available
    from siglona.eval.table1 import shipped_policy_path
    from siglona.envs.robot import RobotConfig

    ok, why = gl_available()
    if not ok:
        pytest.skip(why)
    if not shipped_policy_path().is_file():
        pytest.skip("this copy ships no SigLoMa checkpoint")
    out = tmp_path / "play.mp4"
    assert main(["--steps", "10", "--object", "sphere", "--video", str(out), "--width", "160", "--height", "120",
                 "--device", "cpu"]) == 0
    frames, fps = _read_mp4(out)
    cam = RobotConfig().camera
    # one frame per step, the ego view (camera resolution) beside the 160 x 120 third-person view
    assert frames.shape == (10, max(cam.height, 120), cam.width + 160, 3) and fps == pytest.approx(50)
    ego, third = frames[:, :, :cam.width], frames[:, :, cam.width:]
    assert ego.std() > 5 and third.std() > 5  # drawn scenes, not blank frames
    assert "wrote 10 frames" in capsys.readouterr().out


def test_zero_and_random_agents_act_in_the_action_spec():
    low, high = torch.tensor([-0.75, -0.75, -0.75, -0.785]), torch.tensor([0.75, 0.75, 0.75, 0.785])
    spec = Bounded(low.expand(1, 4), high.expand(1, 4), (1, 4))

    class TD(dict):
        def set(self, k, v):
            self[k] = v
            return self

    zero = make_agent("zero", spec)(TD())["action"]
    assert zero.shape == (1, 4) and torch.count_nonzero(zero) == 0
    rand = make_agent("random", spec)
    torch.manual_seed(0)
    a = torch.cat([rand(TD())["action"] for _ in range(4000)]).double()
    assert (a >= low).all() and (a <= high).all()
    # uniform on [low, high]: mean at the midpoint, variance (high - low)^2 / 12
    np.testing.assert_allclose(a.mean(0).numpy(), 0.0, atol=0.03)
    np.testing.assert_allclose(a.var(0).numpy(), ((high - low).double() ** 2 / 12).numpy(), rtol=0.06)
    with pytest.raises(ValueError, match="--agent must be one of"):
        make_agent("greedy", spec)


def test_bad_arguments_are_one_error(monkeypatch, capsys, tmp_path):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SystemExit) as e:
        main(["--agent", "zero"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "no display" in err and "pass --video out.mp4" in err
    with pytest.raises(SystemExit):
        main(["--object", "teapot", "--video", str(tmp_path / "v.mp4")])
    assert "--object: unknown object 'teapot'" in capsys.readouterr().err


@pytest.mark.needs_go2
def test_sigma_points_go_to_the_world_through_the_ego_camera():
    # The viewer draws the Sigma Points (camera frame, OpenCV axes) in the world: at a posed base,
    # camera_to_world agrees with the camera's mounting (base pose, then the mount's offset and
    # rotation) written out independently.
    import mujoco

    from siglona.envs.robot import RobotConfig, cam_rotation_base_cv
    from siglona.eval.render import camera_to_world, go2_view_model

    cfg = RobotConfig()
    m = go2_view_model(cfg)
    d = mujoco.MjData(m)
    qpos = m.key_qpos[0].copy()
    base, yaw = np.array([0.4, -0.3, 0.33]), 0.7
    qpos[:3], qpos[3:7] = base, [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    R_wb = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    R_wc = R_wb @ cam_rotation_base_cv(cfg.camera.pitch_deg)
    t_wc = base + R_wb @ np.array(cfg.camera.pos)
    p_c = np.array([[0.0, 0.0, 0.8], [0.15, 0.08, 0.7], [-0.2, -0.05, 1.9]])
    np.testing.assert_allclose(camera_to_world(m, d, p_c), p_c @ R_wc.T + t_wc, atol=1e-9)
