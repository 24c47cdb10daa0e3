"""Reading checkpoint files: bad files fail with one error naming the file, nothing in a file runs,
and a policy checkpoint says what it was trained as (task, encoder, experiment)."""

import json
import os
import pickle
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from siglona.checkpoint import (CheckpointError, CheckpointInfo, check_policy_checkpoint, checkpoint_info,
                                checkpoint_kind, expect_kind, load_checkpoint, load_policy_checkpoint,
                                save_checkpoint)
from siglona.envs.controller import shipped_controller_path

CONF = str(Path(__file__).resolve().parents[1] / "conf")
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / "siglona" / "assets" / "siglona_policy.pt"


class MakesDir:
    """Unpickling this object calls ``os.mkdir(path)``: code that runs when a pickle loads."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (os.mkdir, (self.path,))


def _train_state(overrides):
    """A checkpoint as the trainer writes it: weights, counters and ``meta.config``, the resolved
    Hydra config of ``overrides`` as JSON."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=list(overrides))
    resolved = OmegaConf.to_container(cfg, resolve=True)
    return {"actor": {"w": torch.ones(2, 3)}, "critic": {"w": torch.zeros(1)}, "iteration": 4, "frames": 64,
            "lr": 1e-3, "meta": {"config": json.dumps(resolved), "commit": "test"}}


def test_good_file_round_trips(tmp_path):
    state = {"actor": {"w": torch.arange(6.0).reshape(2, 3)}, "iteration": 7, "name": "x"}
    save_checkpoint(tmp_path / "a" / "c.pt", state)
    back = load_checkpoint(tmp_path / "a" / "c.pt")
    assert back["iteration"] == 7 and back["name"] == "x" and torch.equal(back["actor"]["w"], state["actor"]["w"])
    assert not (tmp_path / "a" / "c.pt.tmp").exists()


def test_bad_files_raise_one_error_naming_the_file(tmp_path):
    save_checkpoint(tmp_path / "good.pt", {"actor": {"w": torch.randn(64, 64)}})
    data = (tmp_path / "good.pt").read_bytes()
    files = {
        "truncated.pt": (data[: len(data) // 2], "truncated"),
        "empty.pt": (b"", "truncated or empty"),
        "random.pt": (bytes(range(256)) * 8, "not a torch.save file"),
        "text.pt": (b"hello, world\n", "not a torch.save file"),
    }
    for name, (content, why) in files.items():
        (tmp_path / name).write_bytes(content)
    torch.save(torch.ones(3), tmp_path / "tensor.pt")
    files["tensor.pt"] = (None, "it holds a Tensor")
    for name, (_, why) in files.items():
        with pytest.raises(CheckpointError) as info:
            load_checkpoint(tmp_path / name)
        msg = str(info.value)
        assert msg.startswith(f"{tmp_path / name} is not a siglona checkpoint ("), msg
        assert why in msg and "expected a dict of tensors" in msg, msg
    assert issubclass(CheckpointError, ValueError)
    with pytest.raises(FileNotFoundError, match="nope.pt does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(FileNotFoundError, match="is not a file"):
        load_checkpoint(tmp_path)


def test_pickled_objects_are_refused_unread(tmp_path):
    # A checkpoint holding an object whose unpickling calls os.mkdir: the weights-only load refuses
    # it before anything runs (the directory is not made), and the error neither asks for
    # weights_only=False nor for allow-listing the global.
    marker = tmp_path / "made_by_unpickling"
    torch.save({"actor": {}, "x": MakesDir(marker)}, tmp_path / "obj.pt")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(tmp_path / "obj.pt")
    msg = str(info.value)
    assert not marker.exists()
    assert msg.startswith(f"{tmp_path / 'obj.pt'} is not a siglona checkpoint (it holds Python objects"), msg
    assert "mkdir" in msg and "can run code" in msg, msg
    assert "weights_only" not in msg and "safe_globals" not in msg, msg
    # The same payload as a plain pickle (protocol 2, which the weights-only unpickler parses):
    # refused too; an unrestricted load of it does run it.
    with open(tmp_path / "plain.pkl", "wb") as f:
        pickle.dump({"x": MakesDir(marker)}, f, protocol=2)
    with pytest.raises(CheckpointError, match="mkdir.*can run code|can run code.*mkdir"):
        load_checkpoint(tmp_path / "plain.pkl")
    assert not marker.exists()
    with open(tmp_path / "plain.pkl", "rb") as f:
        pickle.load(f)
    assert marker.is_dir()


def test_checkpoint_info_reads_the_stored_config():
    assert checkpoint_info(_train_state(["+experiment=enc_mlp"])) == CheckpointInfo("siglona", "mlp", "enc_mlp")
    assert checkpoint_info(_train_state([])) == ("siglona", "tcn", "siglona")
    assert checkpoint_info(_train_state(["task=locomotion"])) == ("locomotion", "flat", "locomotion")
    assert checkpoint_info({"actor": {}}) == (None, None, None)
    if SHIPPED_POLICY.is_file():
        assert checkpoint_info(load_checkpoint(SHIPPED_POLICY)) == ("siglona", "tcn", "siglona")


def test_check_policy_checkpoint_names_both_runs(tmp_path):
    path = tmp_path / "a.pt"
    save_checkpoint(path, _train_state(["+experiment=enc_mlp"]))
    state = load_checkpoint(path)
    assert check_policy_checkpoint(state, path, task="siglona", encoder="mlp") == ("siglona", "mlp", "enc_mlp")
    assert check_policy_checkpoint(state, path) == ("siglona", "mlp", "enc_mlp")  # no check asked for
    with pytest.raises(CheckpointError) as info:
        check_policy_checkpoint(state, path, task="siglona", encoder="tcn", run_name="siglona")
    assert str(info.value) == f"{path} was trained as enc_mlp (policy.encoder=mlp), this run is siglona (policy.encoder=tcn)"
    with pytest.raises(CheckpointError, match=r"trained as enc_mlp \(task.name=siglona, policy.encoder=mlp\), "
                                              r"this run is locomotion \(task.name=locomotion, policy.encoder=flat\)"):
        load_policy_checkpoint(path, task="locomotion", encoder="flat", run_name="locomotion")
    with pytest.raises(CheckpointError, match=r"this run has policy.encoder=gru$"):
        check_policy_checkpoint(state, path, encoder="gru")


def test_expect_kind_tells_policy_from_controller(tmp_path):
    policy = _train_state([])
    assert checkpoint_kind(policy) == "policy" and expect_kind(policy, "policy", "p.pt") is policy
    with pytest.raises(CheckpointError, match=r"^p.pt is a policy checkpoint of task siglona \(run siglona\), "
                                              r"expected a low-level controller file"):
        expect_kind(policy, "controller", "p.pt")
    if shipped_controller_path().is_file():
        ctrl = load_checkpoint(shipped_controller_path())
        assert checkpoint_kind(ctrl) == "controller"
        with pytest.raises(CheckpointError, match=r"is a low-level controller file \(siglona-controller/1\), "
                                                  r"expected a policy checkpoint"):
            check_policy_checkpoint(ctrl, shipped_controller_path(), task="siglona")
    no_config = {"actor": {"w": torch.ones(1)}, "meta": {}}
    with pytest.raises(CheckpointError, match="without a stored training config"):
        expect_kind(no_config, "policy", "n.pt")
    with pytest.raises(CheckpointError, match=r"a dict with keys \['hello'\]"):
        expect_kind({"hello": 1}, "policy", "h.pt")
    other = dict(policy, meta={"config": json.dumps({"task": {"name": "juggling"}, "policy": {}})})
    with pytest.raises(CheckpointError, match=r"unknown task \(task.name=juggling\)"):
        expect_kind(other, "policy", "j.pt")
    with pytest.raises(ValueError, match="kind must be one of"):
        expect_kind(policy, "optimizer", "p.pt")
