"""The speed plan (siglona.speed): what speed=auto resolves to for each device, policy kind and
number of processes, said once; speed=eager; and the combinations a plan refuses."""

import dataclasses
import warnings
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

import siglona.speed as speed_module
from siglona.config import ConfigError
from siglona.speed import EAGER, FULL, SpeedPlan, plan_for, resolve_speed

CONF = str(Path(__file__).resolve().parents[1] / "conf")

# what a recurrent policy keeps on a GPU: the env's compiled steps, the physics graph and the Warp
# step kernels; not the graphs of collection and update, the compiled loss and policy call, bf16,
# nor the sync-free reset (and so not its masked reset either)
RECURRENT_ON_CUDA = SpeedPlan(physics_graph=True, compile_task=True, compile_reset=True, compile_controller=True,
                              compile_perception=True, warp_perception=True)


@pytest.fixture
def said(monkeypatch):
    """The warnings resolve_speed gives in the test (each is given once a process: start afresh)."""
    monkeypatch.setattr(speed_module, "_said", set())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught


def _messages(caught):
    return [str(w.message) for w in caught if issubclass(w.category, UserWarning)]


def test_auto_on_cuda_with_a_feed_forward_policy_is_every_part(said):
    assert all(getattr(FULL, f.name) is True for f in dataclasses.fields(SpeedPlan))
    for device in ("cuda", "cuda:1"):
        assert resolve_speed("auto", device) == FULL
    assert _messages(said) == []


def test_auto_on_the_cpu_is_the_eager_plan_said_once(said):
    assert all(getattr(EAGER, f.name) is False for f in dataclasses.fields(SpeedPlan))
    assert resolve_speed("auto", "cpu") is EAGER
    assert resolve_speed("auto", "cpu", recurrent=True, world_size=2) is EAGER
    (message,) = _messages(said)
    assert "speed=auto on cpu" in message and "running eagerly" in message


def test_a_fallback_warning_names_the_caller_outside_the_speed_module(said):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=enc_gru"])
    plan_for(cfg, "cuda")  # through plan_for: two frames of siglona/speed.py above the caller
    resolve_speed("auto", "cpu")  # directly: one frame
    warned = [w for w in said if issubclass(w.category, UserWarning)]
    assert len(warned) == 2
    assert [w.filename for w in warned] == [__file__, __file__]


def test_auto_with_a_recurrent_policy_leaves_graphs_bf16_and_the_compiled_loss_off(said):
    plan = resolve_speed("auto", "cuda", recurrent=True)
    assert plan == RECURRENT_ON_CUDA
    assert resolve_speed("auto", "cuda", recurrent=True, world_size=4) == RECURRENT_ON_CUDA
    (message,) = _messages(said)  # said once, and the processes change nothing more here
    assert "recurrent" in message and "bf16" in message


def test_auto_in_several_processes_updates_outside_a_graph(said):
    plan = resolve_speed("auto", "cuda", world_size=2)
    assert not plan.cudagraph_update
    assert dataclasses.replace(plan, cudagraph_update=True) == FULL  # only the update graph is off
    assert resolve_speed("auto", "cuda", world_size=2) == plan
    (message,) = _messages(said)
    assert "2 processes" in message and "outside a CUDA graph" in message


def test_eager_is_the_eager_plan_everywhere_and_quiet_says_nothing(said):
    for device in ("cpu", "cuda"):
        for recurrent in (False, True):
            assert resolve_speed("eager", device, recurrent=recurrent, world_size=2) is EAGER
    assert resolve_speed("auto", "cpu", quiet=True) is EAGER
    assert resolve_speed("auto", "cuda", recurrent=True, quiet=True) == RECURRENT_ON_CUDA
    assert _messages(said) == []


@pytest.mark.parametrize("value", ["fast", "graphs", "Auto", ""])
def test_an_unknown_speed_is_an_error_naming_the_key(value):
    with pytest.raises(ConfigError, match=rf"speed must be one of auto, eager, got {value!r}"):
        resolve_speed(value, "cpu")


@pytest.mark.parametrize("overrides,device,expected", [
    (["+experiment=siglona"], "cuda", FULL),
    (["+experiment=enc_gru"], "cuda", RECURRENT_ON_CUDA),
    (["+experiment=siglona", "speed=eager"], "cuda", EAGER),
    (["+experiment=siglona"], "cpu", EAGER),
    (["task=locomotion"], "cuda", FULL),
])
def test_plan_for_a_run_config_reads_its_speed_and_policy(overrides, device, expected):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    assert plan_for(cfg, device, quiet=True) == expected
    if expected is FULL:
        assert plan_for(cfg, device, world_size=2, quiet=True) == FULL.replace(cudagraph_update=False)


def test_a_plan_refuses_parts_without_what_they_need():
    with pytest.raises(ConfigError, match="masked_reset needs sync_free_reset"):
        SpeedPlan(masked_reset=True)
    with pytest.raises(ConfigError, match="cudagraph_rollout needs sync_free_reset"):
        FULL.replace(sync_free_reset=False, masked_reset=False)
    with pytest.raises(ConfigError, match="cudagraph_update needs compile_loss"):
        FULL.replace(compile_loss=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        FULL.bf16 = False
    assert EAGER.summary() == "everything eager"
    assert EAGER.replace(sync_free_reset=True, bf16=True).summary() == "sync_free_reset, bf16"


def test_warms_up_only_where_something_compiles_or_captures():
    """A plan warms up (its first iteration compiles or captures) exactly when a compile_* or
    cudagraph_* part is on; the Warp kernels, the masked reset and bf16 alone do not."""
    assert FULL.warms_up and not EAGER.warms_up
    assert not SpeedPlan(sync_free_reset=True, masked_reset=True, warp_perception=True, bf16=True,
                         physics_graph=True).warms_up
    for f in dataclasses.fields(SpeedPlan):
        if f.name.startswith("compile_"):
            assert SpeedPlan(**{f.name: True}).warms_up, f.name
    assert SpeedPlan(sync_free_reset=True, cudagraph_rollout=True).warms_up
    assert SpeedPlan(compile_loss=True, cudagraph_update=True).warms_up
