"""What a controller file may do when it loads: TorchScript (code) loads only under an explicit
``controller_format="torchscript"``; ``task.controller=default`` is the shipped controller only;
a trained one is used after an explicit promotion."""

import zipfile
from pathlib import Path
from typing import Tuple

import numpy as np
import pytest
import torch

from siglona.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from siglona.envs.controller import (TRAINED_CONTROLLER, default_controller_path, load_controller,
                                     promote_controller, resolve_controller_path, shipped_controller_path)

ROOT = Path(__file__).resolve().parents[1]
OBS = 230  # 5 x 46: the proprioceptive history of the SigLoMa task
shipped = pytest.mark.skipif(not shipped_controller_path().is_file(), reason="no controller shipped")


class MarksOnLoad(torch.nn.Module):
    """A linear controller whose ``__setstate__`` (run by ``torch.jit.load``) creates the file
    named in its state: the code a TorchScript archive carries runs while it loads."""

    def __init__(self, marker: str, weight: torch.Tensor):
        super().__init__()
        self.marker = marker
        self.weight = weight

    def forward(self, x):
        return x @ self.weight.t()

    @torch.jit.export
    def __getstate__(self) -> Tuple[str, torch.Tensor, bool]:
        return (self.marker, self.weight, self.training)

    @torch.jit.export
    def __setstate__(self, state: Tuple[str, torch.Tensor, bool]) -> None:
        self.marker = state[0]
        self.training = state[2]
        mark = torch.from_file(state[0], shared=True, size=1, dtype=torch.uint8)  # creates the file
        self.weight = state[1] + 0.0 * mark.float().sum()


@pytest.fixture
def marking_module(tmp_path):
    marker = tmp_path / "marker"
    weight = torch.randn(12, OBS, generator=torch.Generator().manual_seed(0))
    path = tmp_path / "authors_controller.pt"
    torch.jit.script(MarksOnLoad(str(marker), weight)).save(str(path))
    assert not marker.exists()
    return path, marker, weight


def test_torchscript_loads_only_when_asked(marking_module):
    path, marker, weight = marking_module
    with pytest.raises(ValueError) as info:  # the default format: refused, unread
        load_controller(path, obs_size=OBS)
    msg = str(info.value)
    assert str(path) in msg and "task.controller_format=torchscript" in msg and "runs the code" in msg, msg
    assert not marker.exists()
    with pytest.raises(CheckpointError, match="TorchScript archive"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="controller_obs_size"):  # asked for, but no width: not loaded
        load_controller(path, controller_format="torchscript")
    assert not marker.exists()
    with pytest.raises(ValueError, match="task.controller_format must be one of checkpoint, torchscript"):
        load_controller(path, obs_size=OBS, controller_format="jit")
    assert not marker.exists()

    ctrl = load_controller(path, obs_size=OBS, controller_format="torchscript")
    assert marker.exists()  # the file's code ran: what the default refuses to do
    assert ctrl.obs_size == OBS and ctrl.meta == {"format": "torchscript", "path": str(path)}
    x = torch.randn(3, OBS, generator=torch.Generator().manual_seed(1))
    ref = x.double().numpy() @ weight.double().numpy().T
    np.testing.assert_allclose(ctrl(x).double().numpy(), ref, rtol=1e-5, atol=1e-5)


def test_any_zip_with_code_is_refused(tmp_path):
    # A zip with a code/ folder and no constants.pkl still counts as TorchScript (code).
    path = tmp_path / "code.pt"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("archive/code/__torch__.py", "class M(Module): pass\n")
        zf.writestr("archive/data.pkl", b"")
    with pytest.raises(ValueError, match="is a TorchScript module, which siglona loads only when asked"):
        load_controller(path)


@shipped
def test_default_is_the_shipped_controller_only(tmp_path, monkeypatch):
    # A controller in ./outputs/controllers/ (where training runs once copied theirs) is not
    # what "default" means.
    monkeypatch.chdir(tmp_path)
    state = load_checkpoint(shipped_controller_path())
    (tmp_path / TRAINED_CONTROLLER).parent.mkdir(parents=True)
    save_checkpoint(tmp_path / TRAINED_CONTROLLER, dict(state, commit="trained-here"))
    expected = ROOT / "siglona" / "assets" / "go2_controller.pt"
    assert shipped_controller_path().resolve() == expected.resolve()
    for name in (None, "", "default"):
        assert resolve_controller_path(name) == default_controller_path() == shipped_controller_path()
        ctrl = load_controller(name)
        assert ctrl.meta["path"] == str(shipped_controller_path()) and ctrl.meta["commit"] == state["commit"]
    named = load_controller(str(TRAINED_CONTROLLER))  # a trained controller: by its path
    assert named.meta["commit"] == "trained-here"
    assert resolve_controller_path("outputs/x.pt") == Path("outputs/x.pt")


@shipped
def test_promote_checks_and_copies(tmp_path, marking_module):
    src = tmp_path / "run" / "controller.pt"
    src.parent.mkdir()
    src.write_bytes(shipped_controller_path().read_bytes())
    dest = promote_controller(src, tmp_path / "promoted" / "go2.pt")
    assert dest == tmp_path / "promoted" / "go2.pt" and dest.read_bytes() == src.read_bytes()
    x = torch.randn(4, OBS, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(load_controller(dest)(x), load_controller(shipped_controller_path())(x))
    path, marker, _ = marking_module
    with pytest.raises(ValueError, match="TorchScript"):
        promote_controller(path, tmp_path / "ts.pt")
    assert not marker.exists() and not (tmp_path / "ts.pt").exists()
    policy = tmp_path / "checkpoint.pt"
    save_checkpoint(policy, {"actor": {}, "meta": {"config": '{"task": {"name": "locomotion"}}'}})
    with pytest.raises(CheckpointError, match="is a policy checkpoint of task locomotion.*expected a low-level "
                                              "controller file"):
        promote_controller(policy, tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()


@shipped
def test_promote_cli_default_destination(tmp_path, monkeypatch, capsys, marking_module):
    # python -m siglona.envs.controller promote RUN_DIR/controller.pt: into ./outputs/controllers/.
    from siglona.envs.controller import main

    src = tmp_path / "run" / "controller.pt"
    src.parent.mkdir()
    src.write_bytes(shipped_controller_path().read_bytes())
    monkeypatch.chdir(tmp_path)
    main(["promote", str(src)])
    dest = tmp_path / "outputs" / "controllers" / "go2_controller.pt"
    assert dest.read_bytes() == src.read_bytes()
    assert f"use it with: task.controller={dest}" in capsys.readouterr().out
    path, marker, _ = marking_module
    with pytest.raises(SystemExit, match="^promote: .* is a TorchScript module"):
        main(["promote", str(path), "--to", str(tmp_path / "ts.pt")])
    assert not marker.exists() and not (tmp_path / "ts.pt").exists()
