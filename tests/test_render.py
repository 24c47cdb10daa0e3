"""MuJoCo's rendering of the ego camera agrees with siglona's pinhole projection (OpenCV axes)."""

import numpy as np
import pytest

from siglona.envs.robot import RobotConfig, cam_rotation_base_cv
from siglona.eval.render import RolloutRenderer, draw_points, gl_available

pytestmark = pytest.mark.needs_go2


@pytest.fixture(scope="module")
def renderer():
    ok, why = gl_available()
    if not ok:
        pytest.skip(why)
    r = RolloutRenderer(RobotConfig())
    yield r
    r.close()


def test_ego_camera_matches_pinhole_projection(renderer):
    import mujoco

    m, d = renderer.model, renderer.data
    cam = RobotConfig().camera
    qpos = m.key_qpos[0].copy()
    base = np.array([0.3, -0.2, 0.35])
    qpos[:3] = base
    yaw = 0.4
    qpos[3:7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
    R_wb = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    R_wc = R_wb @ cam_rotation_base_cv(cam.pitch_deg)
    t_wc = base + R_wb @ np.array(cam.pos)
    for offset in ([0.0, 0.0, 0.8], [0.15, 0.08, 0.7], [-0.2, -0.05, 0.9]):
        p_c = np.array(offset)
        p_w = R_wc @ p_c + t_wc
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        renderer.ego.update_scene(d, camera="ego")
        renderer._add_points(renderer.ego.scene, p_w[None], (1, 0, 0, 1), size=0.01)
        g = renderer.ego.scene.geoms[renderer.ego.scene.ngeom - 1]
        g.emission = 1.0
        img = renderer.ego.render().astype(int)
        red = (img[..., 0] > 200) & (img[..., 1] < 60) & (img[..., 2] < 60)
        assert red.sum() > 10
        vs, us = np.nonzero(red)
        u = cam.fx * p_c[0] / p_c[2] + cam.cx
        v = cam.fy * p_c[1] / p_c[2] + cam.cy
        # pixel centres sit at +0.5 in MuJoCo's image; the sphere's projection is not exactly a disk
        assert abs(us.mean() + 0.5 - u) < 1.5 and abs(vs.mean() + 0.5 - v) < 1.5, (us.mean(), vs.mean(), u, v)


def test_draw_points_marks_pixels():
    img = np.zeros((10, 12, 3), dtype=np.uint8)
    out = draw_points(img, np.array([[3.0, 4.0], [50.0, 2.0]]), color=(255, 0, 0), radius=1)
    assert (out[3:6, 2:5, 0] == 255).all() and out[..., 0].sum() == 9 * 255
