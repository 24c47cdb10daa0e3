"""The tools: siglona.eval.failure_modes (how table 1's trials end), benchmarks/op_counts.py's counter,
benchmarks/bf16_update.py's gradient comparison and the kernels of benchmarks/perception_kernels.py at
other thread counts."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("threads", [8, 64])
def test_perception_kernel_variants_compute_the_torch_view_and_moments(threads):
    # the package's kernels with another thread count a cloud, as the benchmark runs them: the
    # env's torch view and the transform's torch moments, which the benchmark times them against
    import torch

    pk = _load("perception_kernels", ROOT / "benchmarks" / "perception_kernels.py")
    M, t, obj, bank_p, bank_n = pk.clouds(12, 300, "cpu", seed=4)
    ref = pk.view_torch(M, t, obj.long(), bank_p, bank_n)
    got = pk.view_threads(threads, M, t, obj, bank_p, bank_n)
    torch.testing.assert_close(got[0], ref[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(got[1], ref[1], rtol=1e-6, atol=1e-6)
    assert torch.equal(got[2].long(), ref[2]) and (ref[2] > 0).all()
    _, _, vis, wts = pk.moments_torch(ref[0], ref[1], torch.full((12,), 1.2))
    count, mu, cov = pk.moments_from_sums(*pk.moments_threads(threads, ref[0], ref[1]))
    rc, rmu, rcov = pk._torch_moments(ref[0], wts, vis)
    assert torch.equal(count, rc)
    torch.testing.assert_close(mu, rmu, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cov, rcov, rtol=1e-4, atol=1e-7)


def test_op_counter_counts_ops_and_the_bytes_they_write():
    import torch

    oc = _load("op_counts", ROOT / "benchmarks" / "op_counts.py")
    x = torch.ones(10, 3)  # made outside the counter
    with oc.OpCounter() as c:
        y = x * 2.0  # 30 float32: 120 bytes
        z = y.to(torch.float64).sum(dim=1)  # 30 float64 (240 bytes), then 10 (80 bytes)
        values, idx = torch.max(z.view(2, 5), dim=1)  # 2 float64 and 2 int64: 32 bytes
        torch.empty(100)
    assert c.total == 6  # mul, _to_copy, sum, view, max, empty
    assert c.bytes == 120 + 240 + 80 + 32  # the view and the allocation write nothing
    assert c.where["torchrl / tensordict"] == 6  # no siglona function on the stack
    assert sum(c.bytes_where.values()) == c.bytes and sum(c.where.values()) == c.total
    assert values.tolist() == [2.0 * 3] * 2 and idx.tolist() == [0, 0]


def test_op_counter_speed_auto_is_autos_gpu_plan_without_its_cuda_parts():
    # --speed auto counts what speed=auto leaves eager on a GPU outside its CUDA graphs: the GPU's
    # plan of the config with the graphs and bf16 off; --speed eager every op
    from hydra import compose, initialize_config_dir

    from siglona.speed import EAGER, SpeedPlan

    oc = _load("op_counts", ROOT / "benchmarks" / "op_counts.py")
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        siglona = compose("config", ["+experiment=siglona"])
        gru = compose("config", ["+experiment=enc_gru"])
    on_cpu = dict(compile_task=True, compile_reset=True, compile_controller=True, compile_perception=True,
                  warp_perception=True)
    assert oc.speed_plan("auto", siglona) == SpeedPlan(**on_cpu, sync_free_reset=True, masked_reset=True,
                                                       compile_loss=True, compile_policy=True)
    assert oc.speed_plan("auto", gru) == SpeedPlan(**on_cpu)
    assert oc.speed_plan("eager", siglona) is EAGER and oc.speed_plan("eager", gru) is EAGER


def _failure_modes():
    import siglona.eval.failure_modes as fm

    return fm


def test_failure_outcomes_on_constructed_ends():
    import torch

    fm = _failure_modes()
    fb = (0.10, 0.10, 0.20, 0.20)
    #                 success fell  reached  final |dx|, |dy|, |dyaw|, |dpitch|
    cases = [(True, False, True, [0.01, 0.01, 0.0, 0.0], "success"),
             (False, True, True, [0.50, 0.0, 0.0, 0.0], "fell"),
             (False, False, True, [0.20, 0.0, 0.0, 0.0], "reached"),
             (False, False, False, [0.06, 0.05, 0.15, 0.0], "near"),   # beyond success, within failure
             (False, False, False, [0.0, 0.0, 0.0, 0.20], "far")]      # at a failure bound counts as beyond
    succ, fell, reached, err, want = zip(*cases)
    got = fm.classify(torch.tensor(succ), torch.tensor(fell), torch.tensor(reached), torch.tensor(err), fb)
    assert [fm.OUTCOMES[i] for i in got.tolist()] == list(want)
    signs = torch.tensor([[1.0, 1, 1, 1], [1, 1, 1, 1], [-1, 1, 1, 1], [1, -1, -1, 1], [1, 1, 1, -1]])
    rec = {"outcome": got, "final_err": torch.tensor(err), "final_signed": torch.tensor(err) * signs,
           "in_view": torch.tensor([10.0, 5, 0, 10, 10]),
           "steps": torch.full((5,), 10.0), "min_e_pos": torch.tensor([0.01, 0.2, 0.02, 0.3, 0.4])}
    summary = fm.summarize_outcomes(rec, torch.tensor([0, 0, 1, 1, 1]), ["a", "b"], (0.05, 0.03, 0.10, 0.15))
    assert summary["a"]["success"] == 50.0 and summary["a"]["fell"] == 50.0 and summary["a"]["in_view"] == 75.0
    b = summary["b"]
    assert (b["reached"], b["near"], b["far"]) == pytest.approx((100 / 3, 100 / 3, 100 / 3))
    # timed-out trials of b: dx beyond 0.05 in two of three, dy beyond 0.03 in one, dpitch in one
    assert b["timed_out_beyond"] == pytest.approx({"dx": 200 / 3, "dy": 100 / 3, "dyaw": 100 / 3, "dpitch": 100 / 3})
    assert b["median_min_e_pos"] == pytest.approx(0.3)
    assert (summary["a"]["timed_out"], b["timed_out"]) == (0, 3)
    # signed errors of b's timed-out trials, percentiles by linear interpolation (numpy's default)
    signed = (np.array(err) * signs.numpy())[2:]
    for j, e in enumerate(fm.ERRORS):
        assert b["timed_out_signed"][e] == pytest.approx(list(np.percentile(signed[:, j], [10, 50, 90])))
    assert summary["a"]["timed_out_signed"] == {e: [] for e in fm.ERRORS}  # no timed-out trial
    table = fm.format_signed(summary)
    assert "| b | 3 | -0.160 / +0.000 / +0.048 |" in table and "| a | 0 | - | - | - | - |" in table
    # by start distance, against NumPy's binning: outcomes success, fell, reached, near, far
    rec.update(start_dist=torch.tensor([0.5, 1.2, 1.4, 2.7, 3.0]), first_in=torch.tensor([100.0, 0, 260, 255, 10]),
               last_entry=251)
    rows = fm.timing_by_distance(rec, edges=(1.0, 2.0))
    bins = np.digitize(rec["start_dist"].numpy(), [1.0, 2.0])
    out, first = rec["outcome"].numpy(), rec["first_in"].numpy()
    for i, row in enumerate(rows):
        m = bins == i
        assert row["trials"] == m.sum()
        assert row["success"] == pytest.approx(100 * (out[m] == 0).mean())
        assert row["reached"] == pytest.approx(100 * (out[m] == 2).mean())
        assert row["late"] == pytest.approx(100 * ((out[m] != 0) & (first[m] > 251)).mean())
        assert row["median_first_entry"] == pytest.approx(np.median(first[m][first[m] > 0]))
    assert [r["trials"] for r in rows] == [1, 2, 2] and rows[1]["late"] == 50.0 and rows[2]["late"] == 50.0
    assert "| >= 2.0 | 2 | 0 | 0 | 50 | 132 |" in fm.format_timing(rows, 251)


@pytest.mark.needs_go2
def test_failure_outcomes_agree_with_table1_trials():
    # the shipped policy on this CPU, 2 objects x 6 trials, the same seed: the worlds that
    # siglona.eval.failure_modes counts as successes are those evaluate.py's run_trials counts
    import torch
    from hydra import compose, initialize_config_dir

    from siglona.config import from_dict
    from siglona.eval.table1 import EvalConfig, resolve_checkpoint, run_trials, trial_env, trial_layout

    fm = _failure_modes()
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("evaluate", ["device=cpu", "eval.runs=1", "eval.trials=6", "eval.objects=[apple,box]"])
    ecfg = from_dict(EvalConfig, cfg.eval, "eval")
    per_world = trial_layout(2, 6)
    env, policy, _, _ = trial_env(resolve_checkpoint("default"), cfg, ecfg, "cpu", 12)
    env.set_seed(0)
    rec = fm.trial_outcomes(env, policy, per_world)
    env.set_seed(0)
    success = run_trials(env, policy, per_world, env.base_env.max_steps)
    assert rec["finished"].all()
    assert torch.equal(rec["outcome"] == 0, success)
    assert success.any()  # the shipped policy succeeds in most of these
    assert (rec["steps"] > 0).all() and (rec["in_view"] <= rec["steps"]).all()
    # every success entered the bounds at least a hold before its end; start distances 0.5-3.2 m
    # (objects 1-3 m ahead, +-1 m aside, the gripper 0.41 m ahead of the base)
    hold = env.base_env.hold_steps
    assert (rec["first_in"][success] >= 1).all() and (rec["first_in"][success] <= rec["steps"][success] - hold + 1).all()
    assert ((rec["start_dist"] > 0.3) & (rec["start_dist"] < 3.2)).all(), rec["start_dist"]


def test_bf16_update_compares_float32_and_bf16_gradients_of_one_minibatch():
    import torch

    bu = _load("bf16_update", ROOT / "benchmarks" / "bf16_update.py")
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=50), rng.normal(size=50)
    cos, err = bu._cos_err(torch.tensor(a), torch.tensor(b))
    assert cos == pytest.approx(a @ b / np.linalg.norm(a) / np.linalg.norm(b), rel=1e-12)
    assert err == pytest.approx(np.linalg.norm(b - a) / np.linalg.norm(a), rel=1e-12)

    # --float32 <part>: the part computes in float32 inside the bf16 autocast region
    lin, x = torch.nn.Linear(64, 8), torch.randn(32, 64)
    ref = lin(x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        plain = lin(x)
    assert plain.dtype == torch.bfloat16 and not torch.equal(plain.float(), ref)
    bu._float32_inside(lin)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = lin(x)
    assert inside.dtype == torch.float32 and torch.equal(inside, ref)

    # both passes of a minibatch share parameters and dropout masks: their gradients nearly agree,
    # while two minibatches' do not have to; the last row sums the minibatches
    rows = bu.measure(None, envs=4, minibatches=2, device="cpu", steps=40, float32="encoder")
    assert [r["minibatch"] for r in rows] == [0, 1, "all"]
    for r in rows:
        assert 0.95 < r["actor"][0] <= 1.0 + 1e-9 and r["actor"][1] < 0.3
        assert 0.95 < r["critic"][0] <= 1.0 + 1e-9
    assert len(rows[0]["log_std_grad_f32"]) == 4 and rows[1]["actor_vs_previous_f32"] is not None
