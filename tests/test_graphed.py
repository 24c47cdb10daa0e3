"""GraphedCollector (siglona.rl.graphed): the rollout, the hand-over of state between batches, and
the checks that make a CUDA graph of it safe. On the CPU the hand-over runs without a graph and
must give a plain loop's rollouts bitwise; the replay itself is checked on CUDA."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import TensorDict
from torch import nn

from siglona.rl.graphed import (GraphedCollector, Identity, _get, _StateHandOver, generators, python_state,
                             sync_debug, tensor_state)

from _dummy_env import requires_cuda
from _graph_env import graph_test_env
from _plans import EAGER, SYNC_FREE

CONF = str(Path(__file__).resolve().parents[1] / "conf")


class _Holder:  # what the walker walks into: objects of siglona's own modules
    __module__ = "siglona.testing"


def test_walker_finds_tensors_numbers_and_generators_in_nested_state():
    inner = _Holder()
    inner.x = torch.zeros(3)
    inner.n = 4
    inner.gen = torch.Generator()
    outer = _Holder()
    outer.parts = [inner, {"y": torch.ones(2)}]
    outer.mod = nn.Linear(2, 2)
    outer.data = TensorDict({"z": torch.zeros(1)}, [])  # data, not state: not walked into
    outer.loop = outer
    roots = [("env", outer)]
    paths = {p for _, _, _, p in tensor_state(roots)}
    assert "env.parts[0].x" in paths and "env.parts[1]['y']" in paths
    assert any(p.startswith("env.mod") and p.endswith("['weight']") for p in paths)
    assert not any("z" in p for p in paths)
    state = python_state(roots)
    assert state["env.parts[0].n"] == 4 and state["env.data"] == Identity(outer.data)
    assert state["env.data"] != Identity(TensorDict({"z": torch.zeros(1)}, []))  # an equal copy is another
    assert state["env.parts[1]"] == Identity(outer.parts[1])  # a dict that holds tensors
    assert generators(roots, "cpu") == [inner.gen]


def test_hand_over_puts_a_rebound_state_back_into_its_tensor():
    obj = _Holder()
    obj.state = torch.zeros(2)
    obj.fixed = torch.ones(2)
    first = obj.state
    hand = _StateHandOver([("env", obj)])
    obj.state = obj.state + 3  # functional update, as siglona's transforms do
    obj.fixed.add_(1)  # in place: nothing to hand over
    hand.restore()
    assert obj.state is first and torch.equal(first, torch.full((2,), 3.0))
    assert torch.equal(obj.fixed, torch.full((2,), 2.0))
    obj.state = torch.zeros(3)
    with pytest.raises(RuntimeError, match=r"env\.state changed from \(2,\)"):
        hand.restore()


def test_hand_over_reads_every_new_value_before_it_writes_an_old_tensor():
    """``prev = cur; cur = f(cur)``: the new ``prev`` is the old ``cur`` tensor, which the hand-over
    also writes; in either order of the two attributes, ``prev`` gets the old value of ``cur``."""
    for names in (("cur", "prev"), ("prev", "cur")):
        obj = _Holder()
        for n in names:
            setattr(obj, n, torch.zeros(2) if n == "prev" else torch.ones(2))
        prev0, cur0 = obj.prev, obj.cur
        hand = _StateHandOver([("env", obj)])
        obj.prev, obj.cur = obj.cur, obj.cur + 1
        hand.restore()
        assert obj.prev is prev0 and obj.cur is cur0
        assert torch.equal(prev0, torch.ones(2)) and torch.equal(cur0, torch.full((2,), 2.0)), names


def test_after_a_failed_capture_the_state_is_rebound_unchanged():
    obj = _Holder()
    obj.state = torch.zeros(2)
    first = obj.state
    hand = _StateHandOver([("env", obj)])
    obj.state = torch.full((2,), 7.0)  # what a capture that never ran left in place
    hand.rebind()
    assert obj.state is first and torch.equal(first, torch.zeros(2))


def test_the_warning_names_the_error_that_broke_the_capture():
    env, actor = _build()
    col = GraphedCollector(env, actor, 4, graph=False)
    try:
        try:
            raise RuntimeError("operation not permitted when stream is capturing")
        except RuntimeError:
            raise RuntimeError("CUDA graph capture failed")  # noqa: B904 - the chain a failed capture raises
    except RuntimeError as err:
        with pytest.warns(UserWarning, match=r"\(RuntimeError: operation not permitted .*; then RuntimeError: "
                                             r"CUDA graph capture failed\); collecting eagerly"):
            col._give_up(err)
    assert not col.graph_enabled


def test_sync_debug_names_where_an_op_waited_and_passes_other_warnings_on():
    import warnings

    def waits_for_the_gpu():  # what torch's sync debug mode raises from a synchronizing op
        warnings.warn("called a synchronizing CUDA operation", UserWarning)

    with pytest.warns(UserWarning, match="something else"):
        with sync_debug("cpu") as syncs:
            waits_for_the_gpu()
            warnings.warn("something else", UserWarning)
    assert len(syncs) == 1 and "waits_for_the_gpu" in syncs[0] and "test_graphed.py" in syncs[0], syncs


def test_sync_debug_does_not_count_the_modes_own_notice():
    """Turning the mode on warns once a process that the mode is a prototype ("... does not yet
    detect all synchronizing operations"): that is no op of the rollout, and a search for
    "synchroniz" alone would turn every graph off."""
    import warnings

    notice = ("Synchronization debug mode is a prototype feature and does not yet detect all "
              "synchronizing operations")
    with pytest.warns(UserWarning, match="prototype feature"):
        with sync_debug("cpu") as syncs:
            warnings.warn(notice, UserWarning)
    assert syncs == []


def _code_at(filename, source):
    """The functions of ``source`` as if they were defined in the file ``filename``."""
    space = {}
    exec(compile(source, filename, "exec"), space)
    return space


def test_sync_debug_shows_libraries_of_an_env_inside_a_folder_named_torch():
    """The GPU image keeps its packages in /opt/torch/.venv: tensordict's frames there are shown
    (a filter on "/torch/" in the path would hide them and name only the caller of the
    collector), the frames of torch's own package are not."""
    import os
    import warnings

    def waits_for_the_gpu():
        warnings.warn("called a synchronizing CUDA operation", UserWarning)

    lib = _code_at("/opt/torch/.venv/lib/python3.12/site-packages/tensordict/_td.py",
                   "def update_(f):\n    return f()\n")
    plumbing = _code_at(os.path.join(os.path.dirname(torch.__file__), "_tensor.py"),
                        "def dispatch(f):\n    return f()\n")
    with sync_debug("cpu") as syncs:
        lib["update_"](lambda: plumbing["dispatch"](waits_for_the_gpu))
    assert len(syncs) == 1, syncs
    frames = syncs[0].split(" <- ")
    assert frames[0].endswith("(waits_for_the_gpu)"), frames
    assert "tensordict/_td.py:2 (update_)" in frames, frames
    assert not any("_tensor.py" in f for f in frames), frames


def test_sync_free_resets_merge_without_tensordicts_where():
    """tensordict's ``where(pad=0)`` makes each pad a host scalar, a host-to-device copy that waits
    for the GPU (and breaks a CUDA graph capture): the sync-free reset merges without it, compiled
    or not, and its rollout is the one of the eager plan's TorchRL partial reset, through ``where``."""
    from tensordict import TensorDictBase

    env, actor = _build(speed=SYNC_FREE)
    assert not env.compile_reset_merge
    ref_env, ref_actor = _build(speed=EAGER)
    where = TensorDictBase.where
    calls = []

    def counted(self, *args, **kwargs):
        calls.append(1)
        return where(self, *args, **kwargs)

    outs = {}
    for name, (e, a) in (("sync-free", (env, actor)), ("torchrl", (ref_env, ref_actor))):
        torch.manual_seed(1)
        calls.clear()
        TensorDictBase.where = counted
        try:
            outs[name] = e.rollout(12, a, break_when_any_done=False)
        finally:
            TensorDictBase.where = where
        outs[name + " where calls"] = len(calls)
    assert outs["sync-free where calls"] == 0 and outs["torchrl where calls"] > 0
    a, b = outs["sync-free"], outs["torchrl"]
    assert b["next", "done"].any(), "precondition: worlds reset"
    for key in b.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def _build(extra=(), with_parts=False, speed=SYNC_FREE):
    """The CPU SigLoMa env of 16 worlds in the form of ``speed`` with the policy's primers, and its
    actor (or all its parts)."""
    from siglona.config import to_container
    from siglona.envs.pipeline import make_siglona_env
    from siglona.modules import build_policy

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=[
            "device=cpu", "env.num_envs=16", "logger.writers=[csv]", "task.objects.variants=1", "+experiment=siglona",
            # 0.1 s episodes with staggered starts: worlds finish (and reset) at every step
            "task.base=ideal", "task.episode_s=0.1", "task.stagger_start=true", *extra])
    env = make_siglona_env(cfg, "cpu", speed=speed)
    torch.manual_seed(0)
    parts = build_policy(to_container(cfg.policy), env.action_spec, observation_spec=env.observation_spec)
    for t in parts.primers:
        env.append_transform(t)
    env.set_seed(5)
    return (env, parts) if with_parts else (env, parts.actor)


@pytest.mark.parametrize("extra,speed", [([], SYNC_FREE), ([], SYNC_FREE.replace(compile_perception=True)),
                                         (["perception=kf5hz"], SYNC_FREE), ([], SYNC_FREE.replace(masked_reset=True))],
                         ids=["sim50", "sim50-perception-compiled", "kf5hz", "sim50-masked-reset"])
def test_rollouts_with_the_hand_over_equal_a_plain_loop(extra, speed):
    """Three batches of the collector's eager rollout (the state handed back into the tensors of
    the batch before, as a replay needs) against 24 steps of a plain loop, bitwise, with the
    perception transforms eager or compiled; and the batch has the keys of TorchRL's Collector."""
    from torchrl.collectors import Collector
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    env, actor = _build(extra, speed=speed)
    torch.manual_seed(1)
    col = GraphedCollector(env, actor, 8, graph=False)
    got = [col.next_batch().clone() for _ in range(3)]
    assert got[0].shape == (16, 8)

    env2, actor2 = _build(extra, speed=speed)
    torch.manual_seed(1)
    td, outs = env2.reset(), []
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        for _ in range(24):
            td = actor2(td)
            out, td = env2.step_and_maybe_reset(td)
            outs.append(out.clone())
    ref = torch.stack(outs, -1)
    assert ref["next", "done"].any(0).all(), "precondition: worlds reset at every step"
    for i, batch in enumerate(got):
        part = ref[:, 8 * i:8 * i + 8]
        assert set(batch.keys(True, True)) == set(part.keys(True, True))
        for key in part.keys(True, True):
            assert torch.equal(batch[key], part[key]), (i, key)

    env3, actor3 = _build(extra, speed=speed)
    torchrl_batch = next(iter(Collector(env3, actor3, frames_per_batch=16 * 8, total_frames=-1, device="cpu",
                                        trust_policy=True, auto_register_policy_transforms=False,
                                        track_traj_ids=False)))
    assert set(torchrl_batch.keys(True, True)) == set(got[0].keys(True, True))


def test_a_replay_reads_the_state_that_an_eager_step_left_between_batches():
    """An eager step of the env between two batches (the profile steps it between the capture and
    the replays) rebinds the transforms' state to new tensors; before each replay the collector
    copies it into the tensors that the graph reads, which it holds. A stand-in graph (CPU)
    records at its replay whether each attribute holds its captured tensor, and its value."""
    env, actor = _build()
    col = GraphedCollector(env, actor, 4, graph=False)
    col.next_batch(), col.next_batch()
    hand = _StateHandOver(col._roots)  # the state tensors as the capture takes them
    seen = {}

    class _Replay:
        def replay(self):
            seen.update({p: (_get(o, k) is b, b.clone()) for o, k, b, p in hand.entries})

    col._graph, col._state, col._batch = _Replay(), hand, "the batch"
    with torch.no_grad():
        env.rand_step(env.reset())
    moved = [p for o, k, b, p in hand.entries if _get(o, k) is not b]
    assert len(moved) >= 5, f"precondition: the eager step rebinds the transforms' state, got {moved}"
    now = {p: _get(o, k).clone() for o, k, _, p in hand.entries}
    assert col.next_batch() == "the batch" and col.batches == 3
    assert set(seen) == set(now)
    for p, (bound, value) in seen.items():
        assert bound, p
        torch.testing.assert_close(value, now[p], rtol=0, atol=0, equal_nan=True, msg=p)


@pytest.mark.parametrize("mode", ["sim50", "kf5hz", "raw5hz"])
def test_no_perception_mode_keeps_state_in_python_numbers(mode):
    """The warm-up's check on every perception mode: a rollout changes no Python number (the
    ring indices of the 5 Hz modes are device tensors), so the graph stays on."""
    env, actor = _build([f"perception={mode}"])
    col = GraphedCollector(env, actor, 4, graph=False)
    col.graph_enabled = True  # the warm-up's checks, without a GPU
    col.next_batch()
    col.next_batch()
    assert col.graph_enabled


def test_a_python_number_changed_by_the_rollout_turns_the_graph_off():
    env, actor = _build()
    col = GraphedCollector(env, actor, 4, graph=False)
    col.graph_enabled = True  # the warm-up's checks, without a GPU
    col.next_batch()
    col.next_batch()  # the sim50 pipeline keeps its state in tensors: nothing changes
    assert col.graph_enabled
    holder = _Holder()
    holder.head = 0
    env.base_env._probe = holder

    def bump(td, _step=env.base_env._step):
        holder.head += 1
        holder.cache = TensorDict({}, [])  # a TensorDict replaced each step: stale in a replay
        return _step(td)

    env.base_env._step = bump
    col.batches = 1
    holder.cache = TensorDict({}, [])
    with pytest.warns(UserWarning, match=r"_probe\.cache, .*_probe\.head.*collecting eagerly"):
        batch = col.next_batch()
    assert not col.graph_enabled and batch.shape == (16, 4)


def test_a_dict_of_tensors_replaced_by_the_rollout_turns_the_graph_off():
    """The hand-over follows the containers it found at capture: a dict of tensors that the step
    replaces (instead of updating it) would leave the replay reading the old one."""
    env, actor = _build()
    col = GraphedCollector(env, actor, 4, graph=False)
    col.graph_enabled = True
    col.next_batch()
    holder = _Holder()
    holder.rings = {"x": torch.zeros(16)}
    env.base_env._probe = holder

    def step(td, _step=env.base_env._step):
        holder.rings = {k: v + 1 for k, v in holder.rings.items()}
        return _step(td)

    env.base_env._step = step
    with pytest.warns(UserWarning, match=r"_probe\.rings.*collecting eagerly"):
        col.next_batch()
    assert not col.graph_enabled


def test_graphed_collection_refuses_what_a_graph_cannot_run():
    env, actor = _build(speed=EAGER)
    with pytest.raises(ValueError, match="needs partial resets without host reads"):
        GraphedCollector(env, actor, 4, graph=False)
    env.sync_free_reset = True
    with pytest.raises(ValueError, match="needs a CUDA device"):
        GraphedCollector(env, actor, 4, graph=True)
    with pytest.raises(ValueError, match="warmup must be >= 2"):
        GraphedCollector(env, actor, 4, graph=False, warmup=1)


def test_the_plan_and_the_trainer_refuse_a_graphed_rollout_that_cannot_run():
    from siglona.config import ConfigError
    from siglona.rl.ppo import PPOConfig
    from siglona.rl.trainer import Trainer

    with pytest.raises(ConfigError, match="cudagraph_rollout needs sync_free_reset"):
        EAGER.replace(cudagraph_rollout=True)
    graphed = SYNC_FREE.replace(cudagraph_rollout=True)
    env, parts = _build(with_parts=True)
    with pytest.raises(ValueError, match="needs a CUDA device, the env is on cpu"):
        Trainer(env, parts, PPOConfig(), speed=graphed, progress=False)
    env.sync_free_reset = False
    with pytest.raises(ValueError, match="needs partial resets without host reads"):
        Trainer(env, parts, PPOConfig(), speed=graphed, progress=False)
    parts.recurrent = True
    with pytest.raises(ValueError, match="cudagraph_rollout is for feed-forward policies"):
        Trainer(env, parts, PPOConfig(), speed=graphed, progress=False)


def _graphed_trainer(run_dir, speed, iterations):
    from siglona.rl.ppo import PPOConfig
    from siglona.rl.trainer import Trainer

    env, parts = _build(with_parts=True)
    return env, Trainer(env, parts, PPOConfig(steps_per_env=4, max_iterations=iterations), speed=speed,
                        run_dir=run_dir, progress=False)


def test_trainer_trains_on_the_graphed_collectors_batches(tmp_path, monkeypatch):
    """Trainer.train with the collector of the plan's cudagraph_rollout (here without a graph, on
    the CPU): GAE, the update and the observation statistics take its batches as TorchRL's."""
    env, trainer = _graphed_trainer(tmp_path, SYNC_FREE, 3)
    made = []

    def graphed_collector():
        made.append(GraphedCollector(env, trainer.algo.rollout_policy, trainer.cfg.steps_per_env, graph=False))
        return made[-1]

    monkeypatch.setattr(trainer, "make_collector", graphed_collector)
    before = [p.detach().clone() for p in trainer.algo.loss.parameters()]
    logs = {}
    trainer.train(on_iteration=lambda t, l: logs.update(l))
    assert made and made[0].batches == 3 and trainer.iteration == 3
    assert logs["frames"] == 3 * 16 * 4 and all(torch.isfinite(torch.tensor(v)) for k, v in logs.items()
                                                 if isinstance(v, float))
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, trainer.algo.loss.parameters()))


def test_a_capture_that_fails_falls_back_with_one_warning(tmp_path, monkeypatch):
    """Training under the plan's cudagraph_rollout whose capture fails (a stand-in that raises, as
    a capture does on an op it cannot record; the CUDA device check skipped on this CPU): one
    warning that names the error, after the two warm-up batches, then eager collection, and the
    same weights as training on the collector without a graph (no batch skipped or doubled)."""
    import warnings

    import siglona.rl.graphed as graphed

    check = graphed.check_graphable
    monkeypatch.setattr(graphed, "check_graphable", lambda env, graph=True: check(env, graph=False))

    def capture(self):
        raise RuntimeError("operation not permitted when stream is capturing")

    monkeypatch.setattr(GraphedCollector, "_capture", capture)
    _, trainer = _graphed_trainer(tmp_path / "fails", SYNC_FREE.replace(cudagraph_rollout=True), 4)
    made = []
    make = trainer.make_collector
    monkeypatch.setattr(trainer, "make_collector", lambda: made.append(make()) or made[-1])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer.train()
    said = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert len(said) == 1, said
    assert "RuntimeError: operation not permitted when stream is capturing" in said[0]
    assert said[0].endswith("collecting eagerly")
    (col,) = made
    assert isinstance(col, GraphedCollector) and not col.graph_enabled and not col.captured
    assert trainer.iteration == 4

    env, ref = _graphed_trainer(tmp_path / "eager", SYNC_FREE, 4)
    monkeypatch.setattr(ref, "make_collector",
                        lambda: GraphedCollector(env, ref.algo.rollout_policy, 4, graph=False))
    ref.train()
    for (name, a), b in zip(ref.algo.loss.state_dict().items(), trainer.algo.loss.state_dict().values()):
        assert torch.equal(a, b), name


def _within_eager_spread(batches: dict, parted: int = 0) -> tuple[list, dict]:
    """Every key of every batch of ``batches["graph"]`` within twice the spread of the two eager
    runs (``"eager"``, ``"eager again"``) or 5e-4 of the key's scale, in all worlds but at most
    ``parted`` (those that part from the eager run at any key and batch), else one failure that
    says which worlds and steps are off. Returns ``(err, spread, batch, key)`` for every key, and
    for every parted world its first ``(batch, step, key, err)``."""
    worst, first = [], {}
    for i in range(len(batches["graph"])):
        a, b, c = (batches[k][i] for k in ("eager", "eager again", "graph"))
        assert set(a.keys(True, True)) == set(c.keys(True, True))
        for key in a.keys(True, True):
            x, y, z = a[key], b[key], c[key]
            if not x.numel():
                continue
            if not x.dtype.is_floating_point:
                x, y, z = x.double(), y.double(), z.double()
            spread, err = float((x - y).abs().max()), float((x - z).abs().max())
            worst.append((err, spread, i, key))
            bound = 2.0 * spread + 5e-4 * (1.0 + float(x.abs().max()))
            if err <= bound:
                continue
            # which worlds and steps are off: a stale read moves most worlds (or all that reset)
            # from the batch's first step, the contacts' nondeterminism one world now and then
            off = ((x - z).abs().reshape(*x.shape[:2], -1).amax(-1) > bound).nonzero().tolist()
            for w, step in off:
                first.setdefault(w, (i, step, key, err))
            if len(first) > parted:
                pytest.fail(f"batch {i}, {key}: {err:.3g} off the eager run, whose two runs differ by {spread:.3g} "
                            f"(bound {bound:.3g}); {len({w for w, _ in off})} of {x.shape[0]} worlds off, "
                            f"(world, step) first: {off[:8]}; {len(first)} worlds parted in all, {parted} may")
    return worst, first


def test_the_replay_check_passes_the_eager_spread_and_names_the_worlds_off():
    """The GPU replay test's comparison, on CPU batches [6 worlds, 4 steps]: a replay within the
    eager runs' spread passes; one world off at one step fails, naming it, unless one world may
    part; a second world that parts fails then."""
    torch.manual_seed(0)
    eager = [TensorDict({"obs": torch.randn(6, 4, 3), ("next", "done"): torch.zeros(6, 4, 1, dtype=torch.bool)},
                        [6, 4]) for _ in range(2)]
    again = [td.clone() for td in eager]
    for td in again:
        td["obs"] += 1e-3 * torch.randn(6, 4, 3)
    graph = [td.clone() for td in eager]
    for td in graph:
        td["obs"] += 1e-3 * torch.randn(6, 4, 3)
    worst, first = _within_eager_spread({"eager": eager, "eager again": again, "graph": graph})
    assert sorted((i, str(key)) for _, _, i, key in worst) == [(0, "('next', 'done')"), (0, "obs"),
                                                                (1, "('next', 'done')"), (1, "obs")]
    assert first == {}
    runs = {"eager": eager, "eager again": again, "graph": graph}
    graph[1]["obs"][2, 3, 1] += 0.5
    with pytest.raises(pytest.fail.Exception, match=r"batch 1, obs: .* 1 of 6 worlds off, \(world, step\) first: "
                                                    r"\[\[2, 3\]\]; 1 worlds parted in all, 0 may"):
        _within_eager_spread(runs)
    _, first = _within_eager_spread(runs, parted=1)
    assert list(first) == [2] and first[2][:3] == (1, 3, "obs") and first[2][3] == pytest.approx(0.5, abs=0.01)
    graph[0]["obs"][4, 0, 0] -= 0.5  # a second world, in an earlier batch
    with pytest.raises(pytest.fail.Exception, match=r"batch 1, obs: .* 2 worlds parted in all, 1 may"):
        _within_eager_spread(runs, parted=1)


@requires_cuda
@pytest.mark.parametrize("masked_reset,warp_perception,between",
                         [(False, False, False), (True, False, False), (True, True, False), (True, True, True)],
                         ids=["torch", "masked-reset", "warp-perception", "warp-perception-eager-steps-between"])
def test_graph_replays_equal_the_eager_rollouts(masked_reset, warp_perception, between):  # pragma: no cover - CUDA only
    """Two collectors from the same seeds: eager batches against graph replays (batches 3-5;
    1-2 are the warm-up), every key within the GPU's own run-to-run spread, with resets at every
    step; with the plan's ``masked_reset`` too (the reset's view and Sigma Points in Warp kernels
    that skip the worlds not reset), and with its ``warp_perception`` (the step's as well).
    ``between``: after the first replay, a reset and 3 eager steps of the env outside the
    collector (as the profile runs), which rebind the transforms' state; the next replays must
    read what they left."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    batches = {}
    for name, graph in (("eager", False), ("eager again", False), ("graph", True)):
        env, actor = graph_test_env("cuda", masked_reset=masked_reset, warp_perception=warp_perception)
        torch.manual_seed(1)
        # 4 steps a batch: on an H200 two eager runs stayed within 2.1e-4 for 24 steps, then a few
        # worlds parted by up to 0.78 (contacts amplify the GPU's nondeterminism); 20 steps stay short of that
        col = GraphedCollector(env, actor, 4, graph=graph)
        batches[name] = []
        for i in range(5):
            batches[name].append(col.next_batch().clone())
            if between and i == 2:
                with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
                    td = env.reset()
                    for _ in range(3):
                        _, td = env.step_and_maybe_reset(actor(td))
        if graph:
            assert col.captured, "the capture fell back to eager"
    # two eager runs show how far the GPU's own nondeterminism (contact order, atomics) moves a
    # rollout; the replay must stay within twice that, or within 5e-4 of the key's scale (one
    # pair of eager runs underestimates the spread: two correct runs can differ by up to 6e-4 in
    # `proprio` within 24 steps). A stale read of state is larger at the scales of the keys it
    # touches (0.01-0.1 in critic_obs, sigma_points, T_world_cam, from the first step).
    # One world of the 64 may part: a contact that closes or not on a rounding moves one world's
    # `proprio` by a few hundredths from then on, as it can between two eager runs. A stale read
    # is wrong wherever the stale tensor is read: in every world, or in every world that resets
    # (64 / 15 at each step).
    worst, parted = _within_eager_spread(batches, parted=1)
    # sorted on the numbers: keys are strings or tuples, which do not compare with each other
    print("largest differences to the eager run (graph, eager again, batch, key):",
          sorted(worst, key=lambda w: w[:3], reverse=True)[:5], "; parted worlds (batch, step, key, err):", parted)
    # resets inside the replays (batches 3-5); after ``between``'s full reset no episode of
    # 0.3 s ends within the last batch, so not every batch has one
    assert torch.stack([b["next", "done"] for b in batches["graph"][2:]]).any()
