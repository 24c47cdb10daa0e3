"""Rollout videos: the ego camera with the Sigma Points drawn, and a third-person view.

Rendering uses MuJoCo's renderer on the host (``MUJOCO_GL=egl`` headless). Where no GL backend
exists, :func:`gl_available` says why once and callers skip the video.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

_GL_STATUS: tuple[bool, str] | None = None


def gl_available() -> tuple[bool, str]:
    """(ok, reason): whether MuJoCo can open an offscreen GL context here."""
    global _GL_STATUS
    if _GL_STATUS is None:
        os.environ.setdefault("MUJOCO_GL", "egl")
        try:
            import mujoco

            m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
            r = mujoco.Renderer(m, 8, 8)
            r.close()
            _GL_STATUS = (True, f"MUJOCO_GL={os.environ['MUJOCO_GL']}")
        except Exception as err:  # no libEGL / OSMesa / display
            _GL_STATUS = (False, f"no OpenGL backend for MuJoCo (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {err}")
    return _GL_STATUS


def draw_points(img: np.ndarray, uv: np.ndarray, color=(255, 40, 40), radius: int = 2) -> np.ndarray:
    """Draw filled squares at pixel coordinates ``uv`` [K, 2] (those inside the image)."""
    h, w = img.shape[:2]
    out = img.copy()
    for u, v in np.round(uv).astype(int):
        if 0 <= u < w and 0 <= v < h:
            out[max(0, v - radius):v + radius + 1, max(0, u - radius):u + radius + 1] = color
    return out


def go2_view_model(robot_cfg):
    """The Go2's MjModel with its visual meshes (physics geometry alone where those are missing:
    still drawable)."""
    import dataclasses

    from siglona.envs.robot import build_go2_model

    try:
        return build_go2_model(dataclasses.replace(robot_cfg, visual=True))
    except Exception:  # visual meshes missing
        return build_go2_model(dataclasses.replace(robot_cfg, visual=False))


def write_mp4(path, frames: np.ndarray, fps: int = 50):
    """Write uint8 frames ``[T, H, W, 3]`` (or ``[T, H, W, 1]``) as an H.264 mp4 at ``fps``; odd
    heights or widths get one black row or column (yuv420p needs even sizes). Returns the path."""
    from pathlib import Path

    import imageio.v2 as imageio

    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] not in (1, 3) or frames.dtype != np.uint8:
        raise ValueError(f"write_mp4: frames must be uint8 [T, H, W, 3], got {frames.dtype} {tuple(frames.shape)}")
    if frames.shape[0] == 0:
        raise ValueError("write_mp4: no frames")
    if frames.shape[-1] == 1:
        frames = np.repeat(frames, 3, axis=-1)
    t, h, w, _ = frames.shape
    if h % 2 or w % 2:
        frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(str(path), format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                            macro_block_size=1, ffmpeg_log_level="error") as writer:
        for f in frames:
            writer.append_data(f)
    return path


def side_by_side(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Two uint8 frames ``[H, W, 3]`` next to each other, the shorter one centred vertically on
    black."""
    h = max(left.shape[0], right.shape[0])

    def pad(img):
        top = (h - img.shape[0]) // 2
        return np.pad(img, ((top, h - img.shape[0] - top), (0, 0), (0, 0)))

    return np.concatenate([pad(left), pad(right)], axis=1)


def rollout_states(env, policy, steps: int, deterministic: bool = True):
    """Roll ``policy`` (a callable on the env's tensordict) on a (transformed) LocoManipEnv for
    ``steps`` steps from a reset; yields, for world 0 after every step, ``(qpos [nq] float64, object
    surface points in the world frame [K, 3], Sigma Points in the camera frame [7, 3] or None,
    the step's tensordict)``. Reads world 0's state on the host every step (rendering needs it)."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    base = getattr(env, "base_env", env)
    go2 = getattr(base.base, "go2", None)
    if go2 is None:
        raise ValueError("the env has no simulated Go2 to draw (task.base=ideal)")
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(mode):
        td = env.reset()
        for _ in range(steps):
            td = policy(td)
            step, td = env.step_and_maybe_reset(td)
            qpos = go2.sim.qpos[0].cpu().numpy().astype(np.float64)
            pts = (base.obj_rot[0] @ base.bank.points[base.obj_idx[0]].T).T + base.obj_pos[0]
            nxt = step["next"]
            sigma = nxt["sigma_points"][0].cpu().numpy() if "sigma_points" in nxt.keys() else None
            yield qpos, pts.cpu().numpy(), sigma, step


def add_points(scene, points_w: np.ndarray, rgba, size: float = 0.006):
    """Append a sphere of radius ``size`` at each world point ``[K, 3]`` to an ``MjvScene`` (as many
    as it has room for)."""
    import mujoco as mj

    for p in points_w:
        if scene.ngeom >= scene.maxgeom:
            break
        g = scene.geoms[scene.ngeom]
        mj.mjv_initGeom(g, mj.mjtGeom.mjGEOM_SPHERE, np.array([size, 0, 0]), np.asarray(p, dtype=np.float64),
                        np.eye(3).flatten(), np.asarray(rgba, dtype=np.float32))
        scene.ngeom += 1


def camera_to_world(model, data, points_c: np.ndarray, camera: str = "ego") -> np.ndarray:
    """Points ``[K, 3]`` in a camera's OpenCV frame (x right, y down, z forward, siglona's camera
    convention) to the world frame, at the camera pose of ``data`` (after ``mj_forward``).
    MuJoCo's camera frame looks along -z with y up: OpenCV's is that frame with y and z flipped."""
    import mujoco as mj

    cid = mj.mj_name2id(model, mj.mjtObj.mjOBJ_CAMERA, camera)
    R = data.cam_xmat[cid].reshape(3, 3) * np.array([1.0, -1.0, -1.0])  # flip the y and z columns
    return np.asarray(points_c, dtype=np.float64) @ R.T + data.cam_xpos[cid]


class RolloutRenderer:
    """Renders frames of one world from its state.

    Args:
        robot_cfg: the robot of the run (its camera gives the ego view's intrinsics).
        width, height: third-person frame size (the ego view uses the camera's resolution).
    """

    def __init__(self, robot_cfg, width: int = 320, height: int = 240):
        import dataclasses

        import mujoco

        self.mujoco = mujoco
        cfg = dataclasses.replace(robot_cfg, visual=True)
        self.model = go2_view_model(robot_cfg)
        self.model.vis.global_.offwidth = max(width, cfg.camera.width)
        self.model.vis.global_.offheight = max(height, cfg.camera.height)
        self.data = mujoco.MjData(self.model)
        cam = cfg.camera
        self.cam = cam
        self.ego = mujoco.Renderer(self.model, cam.height, cam.width)
        self.third = mujoco.Renderer(self.model, height, width)

    def _add_points(self, scene, points_w: np.ndarray, rgba, size: float = 0.006):
        add_points(scene, points_w, rgba, size)

    def frame(self, qpos: np.ndarray, object_points_w: np.ndarray | None = None,
              sigma_c: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(ego [H, W, 3], third-person [h, w, 3]) uint8 frames for one state."""
        mj = self.mujoco
        self.data.qpos[:] = qpos
        mj.mj_forward(self.model, self.data)
        self.ego.update_scene(self.data, camera="ego")
        if object_points_w is not None:
            self._add_points(self.ego.scene, object_points_w[::4], (0.9, 0.8, 0.2, 1.0))
        ego = self.ego.render()
        if sigma_c is not None:
            z = np.clip(sigma_c[:, 2], 1e-3, None)
            uv = np.stack([self.cam.fx * sigma_c[:, 0] / z + self.cam.cx, self.cam.fy * sigma_c[:, 1] / z + self.cam.cy], -1)
            ego = draw_points(ego, uv[sigma_c[:, 2] > 1e-3])
        self.third.update_scene(self.data, camera="third_person")
        if object_points_w is not None:
            self._add_points(self.third.scene, object_points_w[::4], (0.9, 0.8, 0.2, 1.0))
        return ego, self.third.render()

    def close(self):
        self.ego.close()
        self.third.close()


def record_rollout(env, policy, steps: int = 150, width: int = 320, height: int = 240,
                   deterministic: bool = True) -> dict[str, np.ndarray] | None:
    """Roll ``policy`` on world 0 of a (transformed) LocoManipEnv and render it.

    Returns ``{"ego": [T, 3, H, W], "third": [T, 3, height, width]}`` uint8 arrays (wandb's
    layout; the ego view at the camera's resolution, the Sigma Points drawn), or None (with one
    warning) where MuJoCo has no GL backend or the env simulates no Go2.
    """
    ok, why = gl_available()
    if not ok:
        warnings.warn(f"rollout video skipped: {why}")
        return None
    base = getattr(env, "base_env", env)
    if getattr(base.base, "go2", None) is None:
        warnings.warn("rollout video skipped: the env has no simulated Go2 (base=ideal)")
        return None
    rr = RolloutRenderer(base.cfg.robot, width=width, height=height)
    ego, third = [], []
    try:
        for qpos, pts, sigma, _ in rollout_states(env, policy, steps, deterministic):
            e, t = rr.frame(qpos, pts, sigma)
            ego.append(e.transpose(2, 0, 1))
            third.append(t.transpose(2, 0, 1))
    finally:
        rr.close()
    return {"ego": np.stack(ego), "third": np.stack(third)}


class EgoSceneRenderer:
    """Depth and target segmentation from the Go2's ego camera, with one object in the scene.

    The object (an :class:`siglona.envs.objects.ObjectGeometry` with its mesh) is a non-colliding mesh
    geom on a mocap body, so that its pose can be set per frame.
    """

    def __init__(self, robot_cfg, geometry):
        import dataclasses

        import mujoco

        from siglona.envs.robot import build_go2_spec

        self.mujoco = mujoco
        spec = build_go2_spec(dataclasses.replace(robot_cfg, visual=False))
        mesh = geometry.mesh
        spec.add_mesh(name="target", uservert=mesh.vertices.astype(float).flatten().tolist(),
                      userface=mesh.faces.astype(int).flatten().tolist())
        body = spec.worldbody.add_body(name="target", mocap=True)
        body.add_geom(name="target", type=mujoco.mjtGeom.mjGEOM_MESH, meshname="target",
                      contype=0, conaffinity=0, rgba=[0.9, 0.6, 0.2, 1.0])
        self.model = spec.compile()
        cam = robot_cfg.camera
        self.cam = cam
        self.model.vis.global_.offwidth = max(640, cam.width)
        self.model.vis.global_.offheight = max(480, cam.height)
        self.data = mujoco.MjData(self.model)
        self.geom_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "target")
        self.renderer = mujoco.Renderer(self.model, cam.height, cam.width)

    def render(self, qpos: np.ndarray, obj_pos: np.ndarray, obj_rot: np.ndarray):
        """(depth [H, W] metres along the optical axis, mask [H, W] bool) for a robot state and an
        object pose (position [3], rotation [3, 3], object -> world)."""
        mj = self.mujoco
        self.data.qpos[:] = qpos
        self.data.mocap_pos[0] = obj_pos
        quat = np.zeros(4)
        mj.mju_mat2Quat(quat, np.ascontiguousarray(obj_rot, dtype=np.float64).reshape(9))
        self.data.mocap_quat[0] = quat
        mj.mj_forward(self.model, self.data)
        r = self.renderer
        r.update_scene(self.data, camera="ego")
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        seg = r.render().copy()
        r.disable_segmentation_rendering()
        mask = (seg[..., 0] == self.geom_id) & (seg[..., 1] == int(mj.mjtObj.mjOBJ_GEOM))
        return depth, mask

    def close(self):
        self.renderer.close()
