"""The run's loggers: one wandb row per iteration, WANDB_MODE honoured, videos as mp4 files."""

import csv

import numpy as np
import pytest
import torch

from siglona.rl.loggers import LoggerConfig, MultiLogger, wandb_mode


class FakeRun:
    """Stands in for the object ``wandb.init`` returns: records its ``log`` calls."""

    def __init__(self, **kwargs):
        self.init_kwargs = kwargs
        self.calls = []
        self.finished = False

    def log(self, data, step=None):
        self.calls.append((dict(data), step))

    def finish(self):
        self.finished = True


@pytest.fixture
def fake_init():
    runs = []

    def init(**kwargs):
        runs.append(FakeRun(**kwargs))
        return runs[-1]

    init.runs = runs
    return init


def _iterations():
    # three iterations of what the trainer logs: losses, env stats, counters
    return [({"loss": 1.0 / (i + 1), "env/success_rate": 0.1 * i, "env/reward/r_hint": 0.5 + i,
              "frames": 4096 * (i + 1), "time_s": 2.0 * (i + 1)}, 4096 * (i + 1)) for i in range(3)]


def _csv_rows(root, name):
    (path,) = root.rglob(f"{name}.csv")
    with open(path) as f:
        return [(int(a), float(b)) for a, b in csv.reader(f)]


def test_log_metrics_is_one_wandb_call_per_iteration(tmp_path, fake_init, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    lg = MultiLogger(LoggerConfig(writers=["csv", "wandb"]), "t", tmp_path, config={"a": 1}, wandb_init=fake_init)
    for logs, step in _iterations():
        lg.log_metrics(logs, step=step)
    lg.close()
    (run,) = fake_init.runs
    assert run.calls == _iterations()  # one call per iteration, every metric of it, at its step
    assert run.finished and run.init_kwargs["config"] == {"a": 1} and run.init_kwargs["name"] == "t"
    assert _csv_rows(tmp_path / "csv", "loss") == [(4096, 1.0), (8192, 0.5), (12288, pytest.approx(1 / 3))]


def test_log_scalar_calls_of_one_step_go_out_as_one_row(tmp_path, fake_init, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    lg = MultiLogger(LoggerConfig(writers=["wandb"]), "t", tmp_path, wandb_init=fake_init)
    (run,) = fake_init.runs
    its = _iterations()
    for i, (logs, step) in enumerate(its):
        for k, v in logs.items():
            lg.log_scalar(k, v, step=step)
        assert len(run.calls) == i  # this iteration's row waits for the next step (or close)
    lg.close()
    assert run.calls == its


@pytest.mark.parametrize("env, cfg_mode, passed", [
    ("online", "offline", None),     # the variable wins: no mode passed, wandb reads WANDB_MODE
    ("offline", "online", None),
    (None, "offline", "offline"),    # no variable: the config's mode
    (None, None, None),              # neither: wandb's own default
])
def test_wandb_mode_env_var_wins(tmp_path, fake_init, monkeypatch, env, cfg_mode, passed):
    if env is None:
        monkeypatch.delenv("WANDB_MODE", raising=False)
    else:
        monkeypatch.setenv("WANDB_MODE", env)
    MultiLogger(LoggerConfig(writers=["wandb"], wandb_mode=cfg_mode), "t", tmp_path, wandb_init=fake_init)
    (run,) = fake_init.runs
    assert run.init_kwargs.get("mode") == passed and ("mode" in run.init_kwargs) == (passed is not None)


def test_wandb_disabled_and_bad_modes(tmp_path, fake_init, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")
    lg = MultiLogger(LoggerConfig(writers=["wandb"], wandb_mode="online"), "t", tmp_path, wandb_init=fake_init)
    assert fake_init.runs == [] and lg.loggers == []
    monkeypatch.setenv("WANDB_MODE", "ofline")
    with pytest.raises(ValueError, match="WANDB_MODE='ofline'"):
        MultiLogger(LoggerConfig(writers=["wandb"]), "t", tmp_path, wandb_init=fake_init)
    monkeypatch.delenv("WANDB_MODE")
    with pytest.raises(ValueError, match="logger.wandb_mode"):
        LoggerConfig(wandb_mode="sometimes")
    assert wandb_mode("disabled") == ("disabled", "disabled")


def _gray_video(t, h, w):
    """[1, T, 3, H, W] uint8, frame i a uniform gray of level 20 i + 10."""
    levels = torch.arange(t, dtype=torch.uint8) * 20 + 10
    return levels.view(1, t, 1, 1, 1).expand(1, t, 3, h, w).contiguous()


def _read_mp4(path):
    import imageio.v2 as imageio

    with imageio.get_reader(str(path), format="FFMPEG") as r:
        fps = r.get_meta_data()["fps"]
        frames = np.stack([f for f in r])  # (list(r) asks len(), which is inf for ffmpeg)
    return frames, fps


def test_video_is_an_mp4_of_every_frame_at_its_fps(tmp_path, fake_init, monkeypatch):
    pytest.importorskip("moviepy")
    import wandb

    monkeypatch.delenv("WANDB_MODE", raising=False)
    lg = MultiLogger(LoggerConfig(writers=["csv", "wandb"]), "t", tmp_path, wandb_init=fake_init)
    t, h, w = 12, 33, 48  # an odd height: padded by one black row for yuv420p
    lg.log_metrics({"loss": 1.0}, step=7)
    lg.log_video("video/ego", _gray_video(t, h, w), step=7, fps=10)
    lg.close()
    frames, fps = _read_mp4(tmp_path / "videos" / "video_ego_7.mp4")
    assert frames.shape == (t, h + 1, w, 3) and fps == pytest.approx(10)
    means = frames[:, :h].reshape(t, -1).mean(axis=1)
    np.testing.assert_allclose(means, 20 * np.arange(t) + 10, atol=3)  # every frame, in order
    assert not list(tmp_path.rglob("*.pt"))
    (run,) = fake_init.runs
    assert [set(d) for d, _ in run.calls] == [{"loss"}, {"video/ego"}] and run.calls[1][1] == 7
    video = run.calls[1][0]["video/ego"]
    assert isinstance(video, wandb.Video)
    frames_w, fps_w = _read_mp4(video._path)  # wandb's own encoding of the frames, at the given fps
    assert len(frames_w) == t and fps_w == pytest.approx(10)


def test_bad_video_is_one_clear_error(tmp_path):
    lg = MultiLogger(LoggerConfig(writers=["csv"]), "t", tmp_path)
    with pytest.raises(ValueError, match=r"\[T, C, H, W\].*\(5, 8, 8, 3\)"):
        lg.log_video("v", np.zeros((5, 8, 8, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="uint8, got float32"):
        lg.log_video("v", np.zeros((5, 3, 8, 8), dtype=np.float32))
