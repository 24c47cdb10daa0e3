"""The perception modes of the pipeline produce the rates and delays they promise; the pipeline
runs the same in the forms of speed=auto and speed=eager."""

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import check_env_specs

from siglona.config import ConfigError
from siglona.envs.pipeline import make_siglona_env

from _plans import AUTO_ON_CPU, EAGER

CONF = str(Path(__file__).resolve().parents[1] / "conf")


def _cfg(mode, extra=(), stagger=False):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        return compose("config", overrides=["device=cpu", "env.num_envs=4", "task.base=ideal",
                                            "task.objects.variants=1", f"perception={mode}",
                                            f"task.stagger_start={str(stagger).lower()}", *extra])


def _env(mode, extra=(), stagger=False, speed=EAGER):
    # stagger_start off by default: the rate tests count steps within one episode per world
    torch.manual_seed(0)  # env.rollout's random actions
    return make_siglona_env(_cfg(mode, extra, stagger), "cpu", speed=speed)


@pytest.mark.parametrize("mode", ["sim50", "kf5hz", "raw5hz"])
def test_specs_and_windows(mode):
    env = _env(mode)
    check_env_specs(env)
    td = env.rollout(12, break_when_any_done=False)
    assert td["next", "sigma_short"].shape == (4, 12, 5, 21)
    assert td["next", "sigma_long"].shape == (4, 12, 10, 21)
    assert "points_c" not in td.keys() and "points_c" not in td["next"].keys()  # raw clouds dropped


def test_kf5hz_measures_at_5hz_with_200ms_latency():
    env = _env("kf5hz", ["perception.measurement.random_phase=false"])
    td = env.rollout(60, break_when_any_done=False)
    valid = td["next", "sigma_meas_valid"]  # [4, 60]
    age = td["next", "sigma_meas_age"]
    # one detection every 10 steps (5 Hz at 50 Hz control), each 10 steps (200 ms) old on arrival
    for w in range(4):
        steps = torch.nonzero(valid[w]).flatten()
        assert len(steps) >= 4
        assert (steps.diff() % 10 == 0).all()  # (a detection of an unseen object is not valid)
        assert (age[w][valid[w]] == 10).all()
    # the filter then runs at 50 Hz: its estimate changes every step once initialised
    kf = td["next", "sigma_points"][0, 20:]
    assert ((kf[1:] - kf[:-1]).abs().sum((-1, -2)) > 0).float().mean() > 0.9


def test_raw5hz_holds_each_detection_until_the_next():
    env = _env("raw5hz", ["perception.measurement.random_phase=false"])
    td = env.rollout(60, break_when_any_done=False)
    s = td["next", "sigma_points"][0]
    changes = torch.nonzero((s[1:] - s[:-1]).abs().sum((-1, -2)) > 0).flatten() + 1
    # the policy's Sigma Points change only when a new detection arrives, every 10 steps
    assert len(changes) >= 4 and (changes.diff() % 10 == 0).all()


def test_sim50_delay_is_at_most_50ms():
    env = _env("sim50", ["perception.noise.scale_std=0", "perception.noise.rot_std=0",
                         "perception.noise.drop_prob=0", "perception.noise.refresh_steps=[1,1]",
                         "perception.blind_spot.enabled=false"])
    noise = env.transform[1]
    env.reset()
    # U(0, 50 ms) rounded to 20 ms steps: 0, 1 or 2 steps of delay
    assert set(noise.delay_steps.tolist()) <= {0, 1, 2}


@pytest.mark.parametrize("stagger", [True, False])
def test_first_episodes_staggered_and_not_counted(stagger):
    # 0.4 s episodes = 20 steps. With stagger_start the first episode of each world ends after a
    # random number of steps (1-20); no episode that ends within the first 20 steps counts (the
    # first episodes, and second ones that end early), every one ending later does.
    env = _env("sim50", ["env.num_envs=32", "task.episode_s=0.4"], stagger=stagger)
    td = env.rollout(45, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)  # [32, 45]
    first_end = done.float().argmax(1)  # step index of each world's first done
    assert done.any(1).all()
    stats = env.base_env.pop_stats()
    if stagger:
        assert len(set(first_end.tolist())) > 5  # the first episodes end at many different steps
        assert (first_end < 20).all()
        assert stats["episodes"] == pytest.approx(float(done[:, 20:].sum())) and stats["episodes"] > 0
    else:
        assert stats["episodes"] == pytest.approx(float(done.sum()))
        # nothing terminates early here unless it succeeded or fell: timeouts all at step 19
        truncated = td["next", "truncated"].squeeze(-1)
        assert (truncated[:, 19] | done[:, :19].any(1)).all()


def test_reward_weights_scaled_by_the_policy_period():
    # task.reward.dt_scale (default): each step's reward is the table-3 weighted sum x 0.02 s, the
    # same episode with dt_scale=false gives exactly 50 x the reward; the per-term sums scale too.
    rewards, terms = [], []
    for scale in ("true", "false"):
        env = _env("sim50", [f"task.reward.dt_scale={scale}"])
        env.set_seed(3)
        torch.manual_seed(1)
        td = env.rollout(20, break_when_any_done=False)
        rewards.append(td["next", "reward"])
        terms.append(env.base_env.ep_terms.clone())
    assert rewards[1].abs().sum() > 0
    torch.testing.assert_close(rewards[0] * 50.0, rewards[1], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(terms[0] * 50.0, terms[1], rtol=1e-4, atol=1e-5)


def test_auto_and_eager_give_the_same_rollout_through_resets():
    # speed=auto's parts that run on a CPU (AUTO_ON_CPU: the task step, the reset and the
    # perception transforms compiled, sync-free partial resets whose view and Sigma Points run as
    # Warp kernels) against speed=eager (TorchRL's partial reset, torch ops): every key of every
    # step of the whole pipeline, through resets at every step (so that both draw the same random
    # numbers), equal to float32 round-off, and the flags and integers exactly.
    from siglona.config import CompiledOrEager
    from siglona.transforms import HistoryStack, SigmaPointTransform

    outs = []
    for plan in (EAGER, AUTO_ON_CPU):
        env = _env("sim50", ["env.num_envs=16", "task.episode_s=0.1"], stagger=True, speed=plan)
        b = env.base_env
        fns = (b._after_physics, b._reset_task, b._place_camera, b._reset_observe)
        compiled = plan is AUTO_ON_CPU
        assert all(isinstance(fn, CompiledOrEager) is compiled for fn in fns)
        assert env.sync_free_reset is compiled and env.compile_reset_merge is compiled
        assert b.cfg.masked_reset is compiled and b.cfg.warp_perception is compiled
        (sigma,) = [t for t in env.transform if isinstance(t, SigmaPointTransform)]
        (history,) = [t for t in env.transform if isinstance(t, HistoryStack)]
        assert sigma.masked_reset is compiled and sigma.warp_step is compiled and history.compiled is compiled
        env.set_seed(5)
        torch.manual_seed(2)
        outs.append(env.rollout(15, break_when_any_done=False))
        if compiled:  # no fallback to eager (the reset merge included)
            assert all(f.compiled is not None for f in fns)
            assert env._reset_merge is not None and env._reset_merge.fn.compiled is not None
            # compiled for fixed shapes (dynamic=False), yet a reset of any number of worlds
            # reuses the graphs: the maths runs over every world, masked, so a varying count of
            # done worlds costs no recompile (one per step would stall a GPU collector)
            from torch._dynamo.utils import counters

            td = outs[-1][:, -1]["next"].exclude("done", "terminated", "truncated")
            graphs = None
            for k in (2, 1, 3, 4):
                mask = (torch.arange(16) < k).view(16, 1)
                env.reset(td.clone().set("_reset", mask))
                td = env.rand_step(td)["next"].exclude("done", "terminated", "truncated")
                if graphs is None:  # these keys differ from the rollout's: the merge's one new graph
                    graphs = counters["stats"]["unique_graphs"]
                    assert graphs > 0
            assert counters["stats"]["unique_graphs"] == graphs
    eager, auto = outs
    assert eager["next", "reward"].abs().sum() > 0
    assert eager["next", "done"].any(0).all(), "precondition: a world done at every step"
    assert set(auto.keys(True, True)) == set(eager.keys(True, True))
    for key in eager.keys(True, True):
        if eager[key].dtype.is_floating_point:
            torch.testing.assert_close(auto[key], eager[key], rtol=1e-4, atol=1e-5, msg=str(key))
        else:
            assert torch.equal(auto[key], eager[key]), key


def test_a_compiled_task_step_that_fails_falls_back_to_the_eager_step():
    # a compiled step that fails on its first call: one warning that names the error, then the
    # eager step, with the eager plan's rollout
    plan = EAGER.replace(compile_task=True)
    runs = []
    for speed in (EAGER, plan):
        env = _env("sim50", ["task.episode_s=0.2"], stagger=True, speed=speed)
        if speed is plan:
            def broken(*args):
                raise RuntimeError("no backend")

            env.base_env._after_physics.compiled = broken
        env.set_seed(5)
        torch.manual_seed(2)
        if speed is plan:
            with pytest.warns(UserWarning, match="speed=auto: the compiled task step failed.*no backend"):
                runs.append(env.rollout(15, break_when_any_done=False))
            assert env.base_env._after_physics.compiled is None
        else:
            runs.append(env.rollout(15, break_when_any_done=False))
    assert runs[0]["next", "reward"].abs().sum() > 0
    for key in runs[0].keys(True, True):
        assert torch.equal(runs[1][key], runs[0][key]), key


@pytest.mark.parametrize("group,key", [("task", "compile"), ("task", "compile_reset"), ("task", "compile_mode"),
                                       ("task", "compile_controller"), ("task", "masked_reset"),
                                       ("task", "warp_perception"), ("env", "sync_free_reset"),
                                       ("env", "masked_reset")])
def test_the_env_refuses_the_speed_parts_as_config_keys(group, key):
    # the speed key decides what runs compiled or as Warp kernels: a per-part key of the task or
    # the env is an error that names it
    cfg = _cfg("sim50", [f"+{group}.{key}=true"])
    with pytest.raises(ConfigError, match=rf"{group}\.{key}"):
        make_siglona_env(cfg, "cpu")
    with pytest.raises(ConfigError, match=rf"{group}\.{key}"):
        make_siglona_env(cfg, "cpu", speed=EAGER)


def test_task_reset_forward_is_checked():
    from siglona.envs.loco_manip import LocoManipConfig

    with pytest.raises(ValueError, match="task.reset_forward"):
        LocoManipConfig(reset_forward="no")


def test_reset_merge_equals_tensordicts_where():
    # ResetMerge (the compiled merge of a partial reset) against tensordict's where, which
    # TorchRL's partial reset calls: nested keys, keys on one side only (zero where missing), bool
    # and long leaves; a leaf it cannot take (another batch shape) falls back to tensordict's where
    from tensordict import TensorDict

    from siglona.envs.batched import ResetMerge

    g = torch.Generator().manual_seed(0)
    n = 6
    reset = torch.tensor([True, False, False, True, True, False])

    def step_data():
        return TensorDict({"obs": torch.randn(n, 3, generator=g), "flag": torch.rand(n, 1, generator=g) > 0.5,
                           "count": torch.randint(0, 9, (n,), generator=g),
                           ("nest", "a"): torch.randn(n, 2, 2, generator=g), "action": torch.randn(n, 4, generator=g)},
                          batch_size=[n])

    def reset_data():
        return TensorDict({"obs": torch.randn(n, 3, generator=g), "flag": torch.zeros(n, 1, dtype=torch.bool),
                           "count": torch.randint(0, 9, (n,), generator=g),
                           ("nest", "a"): torch.randn(n, 2, 2, generator=g), ("nest", "b"): torch.randn(n, generator=g),
                           "fresh": torch.randint(1, 5, (n, 2), generator=g)}, batch_size=[n])

    merge = ResetMerge()
    for _ in range(2):  # the second call reuses the cached key split and the compiled graph
        old, new = step_data(), reset_data()
        ref = old.clone().where(~reset, other=new, pad=0)
        got = merge(old, new, reset)
        assert got is old
        assert set(got.keys(True, True)) == set(ref.keys(True, True))
        for key in ref.keys(True, True):
            assert got[key].dtype == ref[key].dtype, key
            assert torch.equal(got[key], ref[key]), key
        assert (got["action"][reset] == 0).all() and torch.equal(got["fresh"][~reset], torch.zeros(3, 2, dtype=torch.long))
    assert merge.fn.compiled is not None
    odd = step_data()
    odd.batch_size = []
    odd.set("scalar", torch.ones(()))  # no batch dim: tensordict's where, which raises as it does there
    with pytest.raises(RuntimeError):
        odd.clone().where(~reset, other=reset_data(), pad=0)
    with pytest.raises(RuntimeError):
        merge(odd, reset_data(), reset)


def test_perception_transforms_take_their_form_from_the_plan():
    # compile_perception compiles every transform's step, masked_reset and warp_perception give the
    # Sigma Points' masked reset and Warp step; the eager plan none of them, on any device
    from siglona.envs.pipeline import PerceptionConfig, perception_transforms
    from siglona.envs.robot import RobotConfig
    from siglona.transforms import BlindSpotDrift, HistoryStack, SigmaPointNoise, SigmaPointTransform

    cam = RobotConfig().camera
    kinds = (SigmaPointTransform, SigmaPointNoise, BlindSpotDrift, HistoryStack)
    for plan, on in ((EAGER, False), (EAGER.replace(compile_perception=True), True), (AUTO_ON_CPU, True)):
        ts = perception_transforms(PerceptionConfig(), cam, 0.02, speed=plan)
        assert [type(t) for t in ts if isinstance(t, kinds)] == list(kinds)
        assert [bool(t.compiled) for t in ts if isinstance(t, kinds)] == [on] * 4, plan.summary()
        (sp,) = [t for t in ts if isinstance(t, SigmaPointTransform)]
        assert sp.masked_reset is plan.masked_reset and sp.warp_step is plan.warp_perception


@pytest.mark.parametrize("success_end", ["truncate", "terminate"])
def test_success_end_bootstraps_unless_terminal(success_end):
    """Success held for 1 s ends the episode; by default like a time limit (GAE bootstraps the
    final state's value), with ``success_end=terminate`` as a terminal state (no bootstrap)."""
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import step_mdp
    from torchrl.objectives.value import GAE

    from siglona.envs.rotations import quat_from_euler_zyx, quat_rotate

    env = _env("sim50", [f"task.success_end={success_end}", "task.asc.enabled=false"])
    base = env.base_env
    td = env.reset()
    # every robot on its optimal pose (EE on p_opt, optimal yaw and pitch), at rest
    yaw, pitch = base.yaw_opt.clone(), base.pitch_opt.clone()
    ee_b = quat_rotate(quat_from_euler_zyx(yaw, pitch, torch.zeros_like(yaw)), base.gripper_b)
    base.base.xy.copy_(base.p_opt[:, :2] - ee_b[:, :2])
    base.base.yaw.copy_(yaw)
    base.base.pitch.copy_(pitch)
    action = torch.zeros(4, 4)
    action[:, 3] = pitch
    frames = []
    for _ in range(base.hold_steps):
        td["action"] = action
        td = env.step(td)
        frames.append(td.clone())
        td = step_mdp(td)
    roll = torch.stack(frames, 1)  # [4, hold_steps]
    nxt = roll["next"]
    assert not nxt["done"][:, :-1].any() and nxt["done"][:, -1].all() and nxt["success"][:, -1].all()
    terminal = success_end == "terminate"
    assert (nxt["terminated"][:, -1] == terminal).all() and (nxt["truncated"][:, -1] == (not terminal)).all()

    value = 2.5
    critic = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), value), ["proprio"], ["state_value"])
    gae = GAE(gamma=0.9, lmbda=0.8, value_network=critic)
    out = gae(roll)
    r = nxt["reward"][:, -1, 0].double()
    expected = r + (0.0 if terminal else 0.9 * value)
    torch.testing.assert_close(out["value_target"][:, -1, 0].double(), expected, rtol=1e-5, atol=1e-5)


def test_short_episodes_inside_the_first_episode_length_not_counted():
    """Success bounds that every pose meets and a 0.1 s hold: every episode succeeds after 5
    steps, so the staggered worlds end several episodes inside the first 20 steps. Only those
    ending after step 20 count, all successes, each 5 steps long."""
    env = _env("sim50", ["env.num_envs=16", "task.episode_s=0.4", "task.success_hold_s=0.1",
                         "task.geometry.success_bounds=[10,10,10,10]", "task.asc.enabled=false"], stagger=True)
    td = env.rollout(40, break_when_any_done=False)
    done, succ = td["next", "done"].squeeze(-1), td["next", "success"].squeeze(-1)
    assert done[:, :20].sum() > 2 * 16  # beyond the first episodes: short ones inside the window
    stats = env.base_env.pop_stats()
    assert stats["episodes"] == pytest.approx(float(done[:, 20:].sum()))
    assert stats["success_rate"] == pytest.approx(float((done & succ)[:, 20:].sum() / done[:, 20:].sum()))
    assert stats["success_rate"] == 1.0 and stats["episode_length_s"] == pytest.approx(5 * 0.02)


@pytest.mark.parametrize("mode", ["sim50", "kf5hz"])
def test_set_seed_repeats_every_draw_of_the_env_and_its_transforms(mode):
    """env.set_seed(s) before each of two rollouts gives the same rollout at every key, the
    perception noise, blind-spot drift and detection drops included, and the rollout of an env
    built with seed s; without set_seed the second rollout's noise differs."""
    env = _env(mode, ["seed=3"])
    rolls = []
    for _ in range(2):
        env.set_seed(7)
        torch.manual_seed(0)  # the rollout's random actions
        rolls.append(env.rollout(15, break_when_any_done=False))
    torch.manual_seed(0)
    fresh = _env(mode, ["seed=7"]).rollout(15, break_when_any_done=False)
    torch.manual_seed(0)
    again = env.rollout(15, break_when_any_done=False)  # no set_seed: the generators go on
    keys = [k for k in rolls[0].keys(True, True) if rolls[0][k].is_floating_point()]
    assert ("next", "sigma_short") in keys
    for k in keys:
        assert torch.equal(rolls[0][k], rolls[1][k]), k
        assert torch.equal(rolls[0][k], fresh[k]), k
    assert not torch.equal(rolls[0]["next", "sigma_short"], again["next", "sigma_short"])


def test_statistics_of_no_episode_are_left_out():
    """Before any counted episode ends, pop_stats gives no success rate, episode length or reward
    term (not 0); after one, the mean of exactly those episodes."""
    env = _env("sim50", ["env.num_envs=8", "task.episode_s=0.4"])
    env.rollout(5, break_when_any_done=False)
    stats = env.base_env.pop_stats()
    assert stats["episodes"] == 0
    assert not any(k == "success_rate" or k == "episode_length_s" or k.startswith("reward/") for k in stats)
    td = env.rollout(20, break_when_any_done=False)
    done = td["next", "done"].squeeze(-1)
    stats = env.base_env.pop_stats()
    assert stats["episodes"] == pytest.approx(float(done.sum())) and stats["episodes"] > 0
    succ = td["next", "success"].squeeze(-1)
    assert stats["success_rate"] == pytest.approx(float((done & succ).sum() / done.sum()))
    assert stats["episode_length_s"] > 0 and "reward/r_opt" in stats


@pytest.mark.parametrize("starts", ["uniform", "near"])
def test_uniform_start_statistics(starts):
    """The "uniform/..." statistics count only the episodes that began from a uniform start."""
    asc = (["task.asc.enabled=false"] if starts == "uniform" else
           ["task.asc.near_start=1.0", "task.asc.near_end=1.0", "task.asc.fail_start=0.0", "task.asc.fail_end=0.0"])
    env = _env("sim50", ["env.num_envs=16", "task.episode_s=0.4", *asc])
    td = env.rollout(45, break_when_any_done=False)
    nxt = td["next"]
    done, succ = nxt["done"].squeeze(-1), nxt["success"].squeeze(-1)
    stats = env.base_env.pop_stats()
    assert stats["episodes"] == pytest.approx(float(done.sum())) and stats["episodes"] > 0
    if starts == "uniform":
        assert stats["uniform/episodes"] == stats["episodes"]
        assert stats["uniform/success_rate"] == pytest.approx(float((done & succ).sum() / done.sum()))
    else:
        assert stats["uniform/episodes"] == 0 and "uniform/success_rate" not in stats
