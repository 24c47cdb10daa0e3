"""Tests of siglona.modules: TCN, normaliser, encoders, actor / critic, PPO loss, export."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from siglona.modules import (
    TCN,
    EncoderModule,
    ObsNormalizer,
    build_policy,
    export_actor,
    resolve_policy_cfg,
)

SIGMA_VARIANTS = ["tcn", "mlp", "gru", "none"]
ALL_VARIANTS = SIGMA_VARIANTS + ["flat"]
LOW = torch.tensor([-0.8, -2.0, -0.5, -0.6])
HIGH = torch.tensor([0.8, 0.5, 0.5, 0.9])
SHAPES = {
    "proprio": (12,),
    "sigma_short": (5, 21),
    "sigma_long": (10, 21),
    "critic_obs": (7,),
    "policy_obs": (30,),
}
# small networks keep the tests fast; the structure is the one of the defaults
SMALL = {"actor_hidden": [64, 32], "critic_hidden": [64, 32]}


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def _specs(n: int):
    obs = Composite({k: Unbounded((n, *s)) for k, s in SHAPES.items()}, shape=(n,))
    act = Bounded(low=LOW.expand(n, 4), high=HIGH.expand(n, 4), shape=(n, 4))
    return obs, act


def _random_obs(batch: tuple[int, ...]) -> TensorDict:
    # non-zero means and non-unit scales, so that normalisation is not the identity
    td = TensorDict({}, batch_size=batch)
    for i, (k, s) in enumerate(SHAPES.items()):
        td[k] = torch.randn(*batch, *s) * (1.0 + i) + 0.5 * i
    return td


def _policy(variant: str, n: int = 4, **cfg):
    obs, act = _specs(n)
    return build_policy({"encoder": variant, **SMALL, **cfg}, act, obs)


class _ToyEnv(EnvBase):
    """Batched env writing the SigLoMa observation keys; env i's episode lasts ep_len[i] steps."""

    def __init__(self, n: int = 4):
        super().__init__(batch_size=torch.Size([n]), device="cpu")
        obs, act = _specs(n)
        self.observation_spec = obs
        self.action_spec = act
        self.reward_spec = Unbounded((n, 1))
        self.ep_len = torch.arange(n) % 3 + 2
        self.t = torch.zeros(n, dtype=torch.long)

    def _obs(self) -> TensorDict:
        return _random_obs(self.batch_size)

    def _reset(self, tensordict=None):
        mask = torch.ones(self.batch_size, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict["_reset"].reshape(self.batch_size)
        self.t = torch.where(mask, 0, self.t)
        out = self._obs()
        out["done"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        out["terminated"] = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return out

    def _step(self, tensordict):
        self.t = self.t + 1
        done = (self.t >= self.ep_len).unsqueeze(-1)
        out = self._obs()
        out["reward"] = tensordict["action"].sum(-1, keepdim=True)
        out["done"] = done
        out["terminated"] = done.clone()
        return out

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def _env_for(parts, n: int = 4):
    env = _ToyEnv(n)
    return TransformedEnv(env, Compose(*parts.make_primers())) if parts.primers else env


# ------------------------------------------------------------------------------------------
# TCN
# ------------------------------------------------------------------------------------------
def test_tcn_receptive_field_value():
    assert TCN(21, [32, 32, 32], kernel_size=5).receptive_field == 1 + 2 * 4 * (1 + 2 + 4)  # 57
    assert TCN(21, [32, 32, 32], kernel_size=5, convs_per_block=1).receptive_field == 29
    assert TCN(3, [8], kernel_size=3).receptive_field == 5


@pytest.mark.parametrize("convs", [1, 2])
def test_tcn_causality_and_receptive_field(convs):
    tcn = TCN(6, [8, 16, 16], kernel_size=3, dropout=0.1, convs_per_block=convs).eval()
    rf = tcn.receptive_field
    T, t = rf + 20, rf + 10
    x = torch.randn(2, T, 6)
    y = tcn.forward_sequence(x)
    # future inputs do not change the past, but do change the future
    x_future = x.clone()
    x_future[:, t + 1 :] += torch.randn_like(x_future[:, t + 1 :])
    y_future = tcn.forward_sequence(x_future)
    assert torch.equal(y_future[:, : t + 1], y[:, : t + 1])
    assert not torch.allclose(y_future[:, t + 1 :], y[:, t + 1 :])
    # the oldest input inside the receptive field changes the output at t ...
    x_in = x.clone()
    x_in[:, t - rf + 1] += 1.0
    assert (tcn.forward_sequence(x_in)[:, t] - y[:, t]).abs().max() > 1e-6
    # ... and the newest one outside of it does not
    x_out = x.clone()
    x_out[:, t - rf] += 1.0
    assert torch.equal(tcn.forward_sequence(x_out)[:, t], y[:, t])


def test_tcn_shapes_and_last_step():
    tcn = TCN(21, [32, 32, 32], kernel_size=5, dropout=0.1).eval()
    x = torch.randn(2, 3, 10, 21)
    out = tcn(x)
    assert out.shape == (2, 3, 32)
    assert torch.allclose(out, tcn.forward_sequence(x)[..., -1, :], atol=1e-6)
    # each leading element is processed independently of the others
    assert torch.allclose(out[1, 2], tcn(x[1, 2]), atol=1e-6)
    assert tcn(torch.randn(10, 21)).shape == (32,)
    with pytest.raises(ValueError):
        tcn(torch.randn(4, 10, 20))


def test_tcn_dropout_active_in_train_only():
    tcn = TCN(21, [32, 32, 32], kernel_size=5, dropout=0.1)
    x = torch.randn(64, 10, 21)
    tcn.train()
    assert not torch.equal(tcn(x), tcn(x))
    tcn.eval()
    assert torch.equal(tcn(x), tcn(x))


# ------------------------------------------------------------------------------------------
# normaliser
# ------------------------------------------------------------------------------------------
def test_normalizer_matches_numpy_over_batches():
    norm = ObsNormalizer({"vec": 3, ("agent", "win"): 4}, eps=1e-8)
    rng = np.random.default_rng(0)
    seen_vec, seen_win = [], []
    for n in (5, 1, 37, 200):
        vec = rng.normal(3.0, 2.0, size=(n, 3)) * np.array([1.0, 10.0, 0.1])
        win = rng.normal(-1.0, 0.5, size=(n, 2, 6, 4))  # [*B, T, F]: stats per F only
        seen_vec.append(vec.reshape(-1, 3))
        seen_win.append(win.reshape(-1, 4))
        td = TensorDict(
            {"vec": torch.tensor(vec, dtype=torch.float32), "agent": {"win": torch.tensor(win, dtype=torch.float32)}},
            batch_size=[n],
        )
        norm.update(td)
        for key, seen in (("vec", seen_vec), (("agent", "win"), seen_win)):
            ref = np.concatenate(seen).astype(np.float32).astype(np.float64)
            s = norm.stat(key)
            np.testing.assert_allclose(s.mean.numpy(), ref.mean(0), rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(s.var.numpy(), ref.var(0), rtol=1e-10, atol=1e-12)
            assert int(s.count) == ref.shape[0]
    # forward writes ("obs_norm", *key) and leaves the raw values alone
    raw = td.clone()
    out = norm(td)
    assert torch.equal(out["vec"], raw["vec"]) and torch.equal(out["agent", "win"], raw["agent", "win"])
    ref = np.concatenate(seen_win)
    expected = (raw["agent", "win"].double().numpy() - ref.mean(0)) / np.sqrt(ref.var(0) + 1e-8)
    np.testing.assert_allclose(out["obs_norm", "agent", "win"].numpy(), expected, rtol=1e-4, atol=1e-5)
    assert out["obs_norm", "agent", "win"].dtype == torch.float32


def test_normalizer_frozen_clip_state_and_sharing():
    norm = ObsNormalizer({"a": 2, "b": 3})
    mean_ptr = norm.stat("a").mean.data_ptr()
    norm.update(TensorDict(a=torch.randn(50, 2) + 5, b=torch.randn(50, 3), batch_size=[50]))
    assert norm.stat("a").mean.data_ptr() == mean_ptr  # in place: views held by a loss stay valid
    # subset shares the statistics
    sub = norm.subset(["a"])
    assert sub.in_keys == ["a"] and sub.out_keys == [("obs_norm", "a")]
    assert sub.stat("a") is norm.stat("a")
    # frozen: update is a no-op
    norm.frozen = True
    before = {k: v.clone() for k, v in norm.state_dict().items()}
    norm.update(TensorDict(a=torch.randn(50, 2) - 5, b=torch.randn(50, 3), batch_size=[50]))
    assert all(torch.equal(before[k], v) for k, v in norm.state_dict().items())
    assert sub.frozen
    norm.frozen = False
    # no clip by default, clip when asked
    far = TensorDict(a=torch.full((1, 2), 1e3), b=torch.zeros(1, 3), batch_size=[1])
    assert norm(far.clone())["obs_norm", "a"].abs().min() > 100
    clipped = ObsNormalizer({"a": 2, "b": 3}, clip=5.0)
    clipped.load_state_dict(norm.state_dict())
    assert clipped(far.clone())["obs_norm", "a"].abs().max() == 5.0
    # state round trip through torch.load(weights_only=True)
    buf = io.BytesIO()
    torch.save(norm.state_dict(), buf)
    buf.seek(0)
    fresh = ObsNormalizer({"a": 2, "b": 3})
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    x = TensorDict(a=torch.randn(4, 2), b=torch.randn(4, 3), batch_size=[4])
    assert torch.equal(fresh(x.clone())["obs_norm", "a"], norm(x.clone())["obs_norm", "a"])
    with pytest.raises(ValueError):
        norm.update(TensorDict(a=torch.randn(4, 3), b=torch.randn(4, 3), batch_size=[4]))


# ------------------------------------------------------------------------------------------
# encoders and actor
# ------------------------------------------------------------------------------------------
EXPECTED_FEATURE = {  # (actor, critic) feature sizes for SHAPES and the default encoder sizes
    "tcn": (105 + 32 + 12, 105 + 32 + 12 + 7),
    "mlp": (105 + 32 + 12, 105 + 32 + 12 + 7),
    "gru": (105 + 32 + 12, 105 + 32 + 12 + 7),
    "none": (105 + 12, 105 + 12 + 7),
    "flat": (30, 7),
}


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_encoder_feature_shapes(variant):
    parts = _policy(variant)
    batch = (2, 3)
    td = _random_obs(batch)
    if parts.recurrent:
        td["is_init"] = torch.ones(*batch, 1, dtype=torch.bool)
    parts.rollout_policy(td)
    parts.critic(td)
    a, c = EXPECTED_FEATURE[variant]
    assert td["actor_feature"].shape == (*batch, a)
    assert td["critic_feature"].shape == (*batch, c)
    assert td["action"].shape == (*batch, 4)
    assert td["state_value"].shape == (*batch, 1)
    assert td[parts.log_prob_key].shape == batch
    expected_keys = {"tcn": ["proprio", "sigma_short", "sigma_long"], "mlp": ["proprio", "sigma_short", "sigma_long"],
                     "gru": ["proprio", "sigma_short"], "none": ["proprio", "sigma_short"], "flat": ["policy_obs"]}
    assert parts.actor_in_keys == expected_keys[variant]
    # the actor never needs the privileged critic keys
    assert "critic_obs" not in parts.actor.in_keys
    enc = [m for m in parts.actor.modules() if isinstance(m, EncoderModule)]
    assert len(enc) == 1 and enc[0].core.out_features == a
    # every key a network reads moves its feature; a key it does not read does not
    parts.actor.eval()
    parts.critic.eval()
    with torch.no_grad():
        base = td.clone()
        parts.actor(base)
        parts.critic(base)
        for key in SHAPES:
            moved = td.clone()
            moved[key] = moved[key] + 1.0
            parts.actor(moved)
            parts.critic(moved)
            for net, feat in ((parts.actor, "actor_feature"), (parts.critic, "critic_feature")):
                changed = not torch.allclose(moved[feat], base[feat])
                assert changed == (key in net.in_keys), (key, feat)
    # actor and critic do not share encoder weights
    actor_params = {id(p) for p in parts.actor.parameters()}
    assert not actor_params & {id(p) for p in parts.critic.parameters()}


@pytest.mark.parametrize("variant", SIGMA_VARIANTS)
def test_tanh_normal_actions_within_bounds(variant):
    parts = _policy(variant, init_std=5.0)
    td = _random_obs((4096,))
    td["proprio"] *= 50.0
    if parts.recurrent:
        td["is_init"] = torch.ones(4096, 1, dtype=torch.bool)
    with torch.no_grad():
        a = parts.actor(td)["action"]
    assert (a >= LOW).all() and (a <= HIGH).all()
    # the test exercises the bounds: some samples come close to both ends of each dim
    assert ((a - LOW) < 0.05 * (HIGH - LOW)).any(0).all()
    assert ((HIGH - a) < 0.05 * (HIGH - LOW)).any(0).all()
    assert torch.isfinite(td[parts.log_prob_key]).all()


def test_normal_distribution_scale_and_unbounded():
    parts = _policy("flat", distribution="normal", init_std=0.7)
    td = _random_obs((2048,))
    with torch.no_grad():
        parts.actor(td)
    assert torch.allclose(td["scale"], torch.full_like(td["scale"], 0.7))
    assert ((td["action"] < LOW) | (td["action"] > HIGH)).any()  # not squashed into the spec
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        det = parts.actor(td.clone())
    assert torch.equal(det["action"], det["loc"])


# ------------------------------------------------------------------------------------------
# GRU: step by step == recurrent mode
# ------------------------------------------------------------------------------------------
def _gru_step(parts, obs, is_init, h0):
    """Runs the actor step by step (as the collector does); returns locs and input hiddens."""
    h = h0.clone()
    locs, hiddens = [], []
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        for t in range(obs.shape[1]):
            td = obs[:, t].clone()
            td["is_init"] = is_init[:, t, None]
            h = torch.where(is_init[:, t, None, None], 0.0, h)  # what the env's primer does at resets
            td["actor_gru_hidden"] = h
            parts.actor(td)
            hiddens.append(h)
            locs.append(td["loc"])
            h = td["next", "actor_gru_hidden"]
    return torch.stack(locs, 1), torch.stack(hiddens, 1)


def _gru_sequence(parts, obs, is_init, hiddens):
    seq = obs.clone()
    seq["is_init"] = is_init[..., None]
    seq["actor_gru_hidden"] = hiddens
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad(), set_recurrent_mode(True):
        parts.actor(seq)
    return seq["loc"]


@pytest.mark.parametrize("first_init", [True, False])
def test_gru_rolling_equals_recurrent_mode(first_init):
    parts = _policy("gru", gru={"hidden_size": 16, "num_layers": 2})
    head = [m for m in parts.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        head.weight.mul_(100.0)  # make loc sensitive to the hidden state
    B, T = 3, 8
    obs = _random_obs((B, T))
    is_init = torch.zeros(B, T, dtype=torch.bool)
    is_init[:, 0] = first_init
    is_init[1, 3] = True
    is_init[2, 5] = True
    h0 = torch.zeros(B, 2, 16) if first_init else torch.randn(B, 2, 16)
    step, hiddens = _gru_step(parts, obs, is_init, h0)
    seq = _gru_sequence(parts, obs, is_init, hiddens)
    assert torch.allclose(step, seq, atol=1e-5)
    # the resets matter: the sequence run without the mid-episode resets differs after them
    no_reset = is_init.clone()
    no_reset[:, 1:] = False
    seq_no_reset = _gru_sequence(parts, obs, no_reset, hiddens)
    assert torch.allclose(seq_no_reset[0], step[0], atol=1e-5)
    assert torch.allclose(seq_no_reset[1, :3], step[1, :3], atol=1e-5)
    assert not torch.allclose(seq_no_reset[1, 3:], step[1, 3:], atol=1e-3)
    assert not torch.allclose(seq_no_reset[2, 5:], step[2, 5:], atol=1e-3)


def test_gru_primers():
    parts = _policy("gru", gru={"hidden_size": 16})
    assert parts.recurrent
    assert isinstance(parts.primers[0], InitTracker)
    primed = set()
    for p in parts.primers[1:]:
        assert isinstance(p, TensorDictPrimer)
        primed |= set(p.primers.keys())
    assert primed == {"actor_gru_hidden", "critic_gru_hidden"}
    for variant in ("tcn", "mlp", "none", "flat"):
        p = _policy(variant)
        assert p.primers == [] and not p.recurrent and p.rollout_policy is p.actor


# ------------------------------------------------------------------------------------------
# PPO loss on a real rollout
# ------------------------------------------------------------------------------------------
def _rollout(parts, steps: int = 6, n: int = 4):
    env = _env_for(parts, n)
    parts.actor.eval()
    parts.critic.eval()
    with torch.no_grad():
        data = env.rollout(steps, parts.rollout_policy, break_when_any_done=False)
    return data


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_clip_ppo_loss_backward(variant, distribution):
    parts = _policy(variant, distribution=distribution, gru={"hidden_size": 16})
    last = [m for m in parts.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(100.0)  # an actor whose actions depend on the observations
    data = _rollout(parts)
    assert data.batch_size == (4, 6)
    if parts.recurrent:  # the env carried the hidden states and the resets
        assert data["is_init"][:, 0].all() and data["is_init"][:, 1:].any()
        assert data["actor_gru_hidden"][:, 1:].abs().sum() > 0
        assert data["critic_gru_hidden"][:, 1:].abs().sum() > 0
    parts.normalizer.update(data)
    # the normaliser just changed: re-collect with the new statistics so that the stored
    # log-probs are those of the current policy
    data = _rollout(parts)
    data["advantage"] = torch.randn(*data.batch_size, 1)
    data["value_target"] = torch.randn(*data.batch_size, 1)
    loss = ClipPPOLoss(parts.actor, parts.critic, entropy_coeff=0.01)
    assert loss.tensor_keys.sample_log_prob == parts.log_prob_key == "action_log_prob"
    with set_recurrent_mode(parts.recurrent):
        out = loss(data)
    # re-running the actor on the stored raw observations reproduces the stored log-probs
    assert out["kl_approx"].abs() < 1e-4, out["kl_approx"]
    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
    assert torch.isfinite(total)
    total.backward()
    for net in (parts.actor, parts.critic):
        for name, p in net.named_parameters():
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
    for net in (parts.actor, parts.critic):
        enc = next(m for m in net.modules() if isinstance(m, EncoderModule))
        grads = [p.grad.abs().sum() for p in enc.parameters()]
        if variant in ("tcn", "mlp", "gru"):  # "none" and "flat" have no encoder weights
            assert sum(grads) > 0  # the encoder is trained through the loss
    # a later normaliser update is seen by the loss (shared storage, no stale copy)
    parts.normalizer.update(_random_obs((64,)).apply(lambda x: x * 3 + 1))
    with set_recurrent_mode(parts.recurrent), torch.no_grad():
        out2 = loss(data)
    assert out2["kl_approx"].abs() > 1e-3


@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_gae_on_rollout(variant):
    parts = _policy(variant, gru={"hidden_size": 16})
    data = _rollout(parts)
    # recurrent critics cannot be vmapped over (root, next): torchrl's documented switch
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=parts.critic, deactivate_vmap=parts.recurrent)
    with set_recurrent_mode(parts.recurrent), torch.no_grad():
        gae(data)
    assert data["advantage"].shape == (4, 6, 1) and torch.isfinite(data["advantage"]).all()
    if not parts.recurrent:
        return
    # the values of the recurrent pass equal a step-by-step pass over the rollout, for the
    # root observations (stored hidden, is_init) and for the next ones (hidden after the step)
    with torch.no_grad():
        for t in range(data.shape[1]):
            root = parts.critic(data[:, t].exclude("next").clone())
            assert torch.allclose(root["state_value"], data["state_value"][:, t], atol=1e-5)
            nxt = data["next"][:, t].clone()
            nxt["is_init"] = torch.zeros_like(nxt["is_init"])
            nxt = parts.critic(nxt)
            assert torch.allclose(nxt["state_value"], data["next", "state_value"][:, t], atol=1e-5)


# ------------------------------------------------------------------------------------------
# export
# ------------------------------------------------------------------------------------------
@pytest.mark.filterwarnings(
    "ignore::DeprecationWarning", "ignore::torch.jit.TracerWarning", "ignore:The tensor attributes:UserWarning"
)
@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
@pytest.mark.parametrize("variant", ALL_VARIANTS)
def test_export_matches_deterministic_actor(variant, distribution):
    parts = _policy(variant, distribution=distribution, gru={"hidden_size": 16})
    parts.normalizer.update(_random_obs((256,)))
    last = [m for m in parts.actor.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.mul_(100.0)  # spread the actions over the range
    parts.actor.eval()
    exported = export_actor(parts.actor)
    assert exported.input_keys == parts.actor_in_keys
    B = 5
    td = _random_obs((B,))
    inputs = [td[k] for k in exported.input_keys]
    if parts.recurrent:
        td["is_init"] = torch.zeros(B, 1, dtype=torch.bool)
        td["actor_gru_hidden"] = torch.randn(B, 1, 16)
        inputs.append(td["actor_gru_hidden"])
    traced = torch.jit.trace(exported, tuple(inputs))
    buf = io.BytesIO()
    torch.jit.save(traced, buf)  # a small file to ship (e.g. the low-level controller)
    buf.seek(0)
    traced = torch.jit.load(buf)
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        eager = parts.actor(td.clone())
        out = traced(*inputs)
        action = out[0] if parts.recurrent else out
        assert action.std(0).min() > 1e-3  # not a constant
        assert torch.allclose(action, eager["action"], atol=1e-5)
        if parts.recurrent:
            assert torch.allclose(out[1], eager["next", "actor_gru_hidden"], atol=1e-5)
        # another batch size through the same traced module (same number of batch dims)
        td2 = _random_obs((7,))
        inputs2 = [td2[k] for k in exported.input_keys]
        if parts.recurrent:
            td2["is_init"] = torch.ones(7, 1, dtype=torch.bool)
            inputs2.append(torch.zeros(7, 1, 16))
        out2 = traced(*inputs2)
        eager2 = parts.actor(td2)
        assert torch.allclose(out2[0] if parts.recurrent else out2, eager2["action"], atol=1e-5)
        # the eager export itself takes any leading batch dims
        td3 = _random_obs((3, 2))
        inputs3 = [td3[k] for k in exported.input_keys]
        if parts.recurrent:
            td3["is_init"] = torch.ones(3, 2, 1, dtype=torch.bool)
            inputs3.append(torch.zeros(3, 2, 1, 16))
        out3 = exported(*inputs3)
        eager3 = parts.actor(td3)
        assert torch.allclose(out3[0] if parts.recurrent else out3, eager3["action"], atol=1e-5)
    if variant in ("tcn", "gru"):  # torch.export (the route to ONNX) takes it as well
        program = torch.export.export(exported, tuple(inputs))
        out_ep = program.module()(*inputs)
        assert torch.allclose(out_ep[0] if parts.recurrent else out_ep, action, atol=1e-5)
    # the export is a snapshot: later training does not change it
    with torch.no_grad():
        last.weight.mul_(0.0)
        assert torch.allclose(traced(*inputs)[0] if parts.recurrent else traced(*inputs), action, atol=1e-5)


# ------------------------------------------------------------------------------------------
# config and checkpoints
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cfg, word",
    [
        ({"encoder": "lstm"}, "encoder"),
        ({"distribution": "beta"}, "distribution"),
        ({"actor_hidden": [512, 0, 128]}, "actor_hidden[1]"),
        ({"critic_hidden": [-1]}, "critic_hidden[0]"),
        ({"tcn": {"kernel_size": 0}}, "tcn.kernel_size"),
        ({"tcn": {"channels": []}}, "tcn.channels"),
        ({"gru": {"hidden_size": 0}}, "gru.hidden_size"),
        ({"mlp_encoder_hidden": [64, 0]}, "mlp_encoder_hidden[1]"),
        ({"init_std": 0.0}, "init_std"),
        ({"tcn": {"dropout": 1.5}}, "tcn.dropout"),
        ({"tcn": {"impl": "fft"}}, "tcn.impl"),
        ({"actr_hidden": [1]}, "actr_hidden"),
        ({"tcn": {"kernal": 3}}, "tcn.kernal"),
    ],
)
def test_cfg_errors_name_the_key(cfg, word):
    with pytest.raises(ValueError, match=word.replace("[", r"\[").replace("]", r"\]")):
        resolve_policy_cfg(cfg)


def test_cfg_omegaconf_and_defaults():
    from omegaconf import OmegaConf

    c = resolve_policy_cfg(OmegaConf.create({"encoder": "mlp", "obs_keys": {"critic": [["priv", "x"]]}}))
    assert c["encoder"] == "mlp" and c["actor_hidden"] == [512, 256, 128]
    assert c["tcn"] == {"channels": [32, 32, 32], "kernel_size": 5, "dropout": 0.1, "convs_per_block": 2,
                        "impl": "auto"}
    assert c["obs_keys"]["critic"] == [("priv", "x")] and c["obs_keys"]["short"] == "sigma_short"
    assert c["distribution"] == "tanh_normal" and c["normalize_obs"] is True


def test_default_sizes_and_no_normalizer():
    obs, act = _specs(2)
    parts = build_policy({}, act, obs)  # SigLoMa defaults
    linears = [m for m in parts.actor.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linears] == [512, 256, 128, 4]
    tcn = next(m for m in parts.actor.modules() if isinstance(m, TCN))
    assert tcn.channels == [32, 32, 32] and tcn.kernel_size == 5 and tcn.receptive_field == 57
    raw = build_policy({"normalize_obs": False, **SMALL}, act, obs)
    assert raw.normalizer is None
    td = _random_obs((2,))
    raw.actor(td)
    raw.critic(td)
    assert "obs_norm" not in td.keys()
    assert raw.actor_in_keys == ["proprio", "sigma_short", "sigma_long"]


def test_checkpoint_roundtrip_weights_only():
    parts = _policy("tcn")
    parts.normalizer.update(_random_obs((128,)))
    state = {"actor": parts.actor.state_dict(), "critic": parts.critic.state_dict(),
             "normalizer": parts.normalizer.state_dict()}
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    fresh = _policy("tcn")
    fresh.actor.load_state_dict(loaded["actor"])
    fresh.critic.load_state_dict(loaded["critic"])
    fresh.normalizer.load_state_dict(loaded["normalizer"])
    td = _random_obs((8,))
    for p in (parts, fresh):
        p.actor.eval()
        p.critic.eval()
    with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
        a = parts.actor(td.clone())["action"]
        b = fresh.actor(td.clone())["action"]
        va, vb = parts.critic(td.clone())["state_value"], fresh.critic(td.clone())["state_value"]
    assert torch.equal(a, b) and torch.equal(va, vb)
    # actor, critic and the shared normaliser hold the same statistics after loading
    assert torch.equal(fresh.normalizer.stat("proprio").mean, parts.normalizer.stat("proprio").mean)


def test_bounded_tanh_normal_equals_torchrl_tanh_normal():
    # Same distribution as torchrl's TanhNormal with the same bounds (which it reads back to
    # the host on construction); here nothing is read back.
    from torchrl.modules import TanhNormal

    from siglona.modules import BoundedTanhNormal

    g = torch.Generator().manual_seed(0)
    loc, scale = torch.randn(64, 4, generator=g) * 2, torch.rand(64, 4, generator=g) + 0.05
    ours, ref = BoundedTanhNormal(loc, scale, LOW, HIGH), TanhNormal(loc, scale, low=LOW, high=HIGH)
    torch.manual_seed(1)
    a = ours.sample()
    torch.manual_seed(1)
    b = ref.sample()
    torch.testing.assert_close(a, b)
    assert bool(((a >= LOW) & (a <= HIGH)).all())
    torch.testing.assert_close(ours.log_prob(a), ref.log_prob(a))
    torch.testing.assert_close(ours.deterministic_sample, ref.deterministic_sample)
    # the deterministic action is the affine image of tanh(loc) (float64 reference)
    expect = (HIGH.double() + LOW.double()) / 2 + (HIGH.double() - LOW.double()) / 2 * torch.tanh(loc.double())
    torch.testing.assert_close(ours.deterministic_sample.double(), expect, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("T,dilation", [(10, 1), (10, 2), (10, 4), (3, 4), (1, 1)])
def test_causal_conv_matches_direct_sum(T, dilation):
    # The causal dilated convolution against its definition, in float64:
    # y[o, t] = b[o] + sum_{c, j} W[o, c, j] x[c, t - (k - 1 - j) d]   (x = 0 before t = 0)
    from siglona.modules.tcn import _CausalConv1d

    torch.manual_seed(0)
    conv = _CausalConv1d(3, 4, kernel_size=5, dilation=dilation).double()
    x = torch.randn(2, 3, T, dtype=torch.float64)
    W, b, xn = conv.weight.detach().numpy(), conv.bias.detach().numpy(), x.numpy()
    ref = np.broadcast_to(b[None, :, None], (2, 4, T)).copy()
    for t in range(T):
        for j in range(5):
            s = t - (4 - j) * dilation
            if s >= 0:
                ref[:, :, t] += xn[:, :, s] @ W[:, :, j].T
    np.testing.assert_allclose(conv(x).detach().numpy(), ref, rtol=1e-12, atol=1e-12)
    # the matrix-product form on [N, T, C] (taps that read only padding skipped) is the same sum
    y_ntc = conv.forward_ntc(x.transpose(1, 2)).transpose(1, 2)
    np.testing.assert_allclose(y_ntc.detach().numpy(), ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("T", [10, 5, 1])
def test_tcn_gemm_equals_conv_with_gradients(T):
    # Both computations of one TCN (float64): same outputs, same parameter and input gradients.
    torch.manual_seed(1)
    tcn = TCN(7, [16, 12, 12], kernel_size=5, dropout=0.0, convs_per_block=2).double()
    x = torch.randn(3, 4, T, 7, dtype=torch.float64, requires_grad=True)
    grads = {}
    for impl in ("conv", "gemm", "last"):
        tcn.impl = impl
        tcn.zero_grad()
        x.grad = None
        y = tcn(x)
        seq = tcn.forward_sequence(x)
        (y.square().sum() + seq.sin().sum()).backward()
        grads[impl] = (y.detach(), seq.detach(), x.grad.clone(), [p.grad.clone() for p in tcn.parameters()])
    y0, s0, gx0, gp0 = grads["conv"]
    for impl in ("gemm", "last"):  # "last": forward() computes only the steps its output needs
        y1, s1, gx1, gp1 = grads[impl]
        torch.testing.assert_close(y1, y0, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(s1, s0, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gx1, gx0, rtol=1e-12, atol=1e-12)
        for a, b in zip(gp1, gp0):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert TCN(7, [8], impl="auto")._use_gemm(torch.zeros(1, 2, 7)) is False  # CPU input: conv
    with pytest.raises(ValueError, match="impl"):
        TCN(7, [8], impl="fft")


def test_tcn_last_computes_only_the_steps_the_last_output_reads():
    """impl="last" with the SigLoMa setting: the steps each convolution computes, counted by hand
    from the dilations (1, 2, 4) and kernel 5: block 3 needs its output at 9 only, so its first
    convolution at 9, 5, 1; block 2 its output at 1, 5, 9 and so its first convolution at the odd
    steps; block 1 its output at the odd steps, which read every input step."""
    tcn = TCN(21, [32, 32, 32], kernel_size=5, impl="last")
    first, plan = tcn._plan(10)
    steps = [rows.n_out for _, convs, _ in plan for rows in convs]
    assert first == 0 and steps == [10, 5, 5, 3, 3, 1] and sum(steps) == 27
    assert [p for p, _, _ in plan] == [list(range(10)), [1, 3, 5, 7, 9], [1, 5, 9]]
    # block 2's convolutions read the odd steps, dilation 2 = one row apart: its first computes
    # every odd step (tap j reads 4 - j rows back: output 1 reads four rows of padding), its
    # second every other one of them, 1, 5 and 9
    assert tuple(plan[1][1][0]) == (4, 0, (0, 1, 2, 3, 4), 1, 5)
    assert tuple(plan[1][1][1]) == (4, 0, (0, 1, 2, 3, 4), 2, 3)
    # block 1's second convolution: the odd steps (every second row) from all ten
    assert plan[0][1][1].stride == 2 and plan[0][2] == (1, 10, 2)
    # a window longer than the receptive field (57): the oldest steps are never read
    first, _ = tcn._plan(60)
    assert first == 60 - 57


@pytest.mark.parametrize("T,kernel,convs,levels", [(10, 5, 2, 3), (13, 3, 1, 4), (7, 2, 3, 2), (9, 1, 2, 3),
                                                    (1, 5, 2, 3), (64, 5, 2, 3), (20, 4, 2, 5)])
def test_tcn_last_equals_a_numpy_reference(T, kernel, convs, levels):
    """impl="last" against the TCN written out in float64 NumPy, every step, every tap, from the
    definition (causal dilated convolutions, ELU, residual): the last output, for settings whose
    progressions of steps differ (kernels 1-5, windows shorter and longer than the field)."""
    torch.manual_seed(2)
    channels = [6 + i for i in range(levels)]
    tcn = TCN(3, channels, kernel_size=kernel, dropout=0.0, convs_per_block=convs, impl="last").double()
    x = torch.randn(4, T, 3, dtype=torch.float64)

    def elu(v):
        return np.where(v > 0, v, np.expm1(np.minimum(v, 0)))

    h = x.numpy()  # [N, T, C]
    for block in tcn.blocks:
        y = h
        for layer in block.net:
            if not isinstance(layer, torch.nn.Conv1d):
                y = elu(y) if isinstance(layer, torch.nn.ELU) else y
                continue
            W, b, d = layer.weight.detach().numpy(), layer.bias.detach().numpy(), layer.dilation[0]
            out = np.tile(b, (y.shape[0], T, 1))
            for t in range(T):
                for j in range(kernel):
                    s = t - (kernel - 1 - j) * d
                    if s >= 0:
                        out[:, t] += y[:, s] @ W[:, :, j].T
            y = out
        if isinstance(block.downsample, torch.nn.Conv1d):
            res = h @ block.downsample.weight.detach().numpy()[:, :, 0].T + block.downsample.bias.detach().numpy()
        else:
            res = h
        h = elu(y + res)
    np.testing.assert_allclose(tcn(x).detach().numpy(), h[:, -1], rtol=1e-10, atol=1e-12)


def test_tcn_last_under_torch_compile():
    """The compiled loss and policy call the TCN under torch.compile: the pruned products compile
    (their plan is Python of the window length) and equal eager, forward and gradients."""
    torch.manual_seed(0)
    tcn = TCN(5, [8, 8], kernel_size=3, dropout=0.0, impl="last")
    x = torch.randn(4, 6, 5, requires_grad=True)
    ref = TCN(5, [8, 8], kernel_size=3, dropout=0.0, impl="conv")
    ref.load_state_dict(tcn.state_dict())
    y = torch.compile(tcn)(x)
    assert 6 in tcn._plans  # built while compiling
    torch.testing.assert_close(y, ref(x), rtol=1e-5, atol=1e-6)
    (gx,) = torch.autograd.grad(y.square().sum(), x)
    (gr,) = torch.autograd.grad(ref(x).square().sum(), x)
    torch.testing.assert_close(gx, gr, rtol=1e-5, atol=1e-6)


def _gru_batch(parts, B=6, T=8, seed=0):
    """A [B, T] batch with resets inside the rows and stored (input) hidden states."""
    g = torch.Generator().manual_seed(seed)
    td = _random_obs((B, T))
    is_init = torch.rand(B, T, generator=g) < 0.2
    is_init[:, 0] = torch.rand(B, generator=g) < 0.5
    td["is_init"] = is_init[..., None]
    for key in ("actor_gru_hidden", "critic_gru_hidden"):
        h = torch.randn(B, T, 1, 16, generator=g)
        td[key] = torch.where(is_init[..., None, None], 0.0, h)  # the primer's zero at resets
    return td


def test_gru_scan_backend_equals_pad_backend_with_gradients():
    """torchrl's two recurrent backends, the masked scan (default here) and the split-and-pad
    cuDNN path, give the same sequence outputs and the same gradients for the same weights."""
    ref = _policy("gru", gru={"hidden_size": 16, "backend": "pad"})
    scan = _policy("gru", gru={"hidden_size": 16, "backend": "scan"})
    scan.actor.load_state_dict(ref.actor.state_dict())
    scan.critic.load_state_dict(ref.critic.state_dict())
    td = _gru_batch(ref)
    w = torch.randn(*td.shape, 4, generator=torch.Generator().manual_seed(5))
    results = []
    for parts in (ref, scan):
        out = td.clone()
        with set_interaction_type(InteractionType.DETERMINISTIC), set_recurrent_mode(True):
            parts.actor(out)
            parts.critic(out)
        (out["loc"] * w).sum().backward()
        out["state_value"].sum().backward()
        grads = {n: p.grad.clone() for n, p in [*parts.actor.named_parameters(), *parts.critic.named_parameters()]
                 if "gru" in n}
        results.append((out["loc"].detach(), out["state_value"].detach(), grads))
    (loc_r, v_r, g_r), (loc_s, v_s, g_s) = results
    torch.testing.assert_close(loc_s, loc_r, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(v_s, v_r, rtol=1e-5, atol=1e-5)
    assert g_r.keys() == g_s.keys() and len(g_r) == 8  # 4 tensors per GRU, actor and critic
    for n in g_r:
        assert g_r[n].abs().sum() > 0, n
        torch.testing.assert_close(g_s[n], g_r[n], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("layers", [1, 2])
def test_gru_step_equals_torchrl_step_mode(layers):
    """The encoder's own GRU step (no host read) is torchrl GRUModule's step mode: hidden state
    zeroed where is_init, one cuDNN step, ("next", hidden) written."""
    parts = _policy("gru", gru={"hidden_size": 16, "num_layers": layers})
    enc = [m for m in parts.actor.modules() if isinstance(m, EncoderModule)][0]
    g = torch.Generator().manual_seed(2)
    td = _random_obs((5,))
    td["is_init"] = torch.tensor([True, False, True, False, False])[:, None]
    td["actor_gru_hidden"] = torch.randn(5, layers, 16, generator=g)
    ours, theirs = td.clone(), td.clone()
    with torch.no_grad():
        enc._gru_step(ours, ours["sigma_short"][:, -1])
        theirs["actor_gru_in"] = theirs["sigma_short"][:, -1]
        enc.gru(theirs)  # torchrl's own step mode
    for key in ("actor_gru_out", ("next", "actor_gru_hidden")):
        torch.testing.assert_close(ours[key], theirs[key], rtol=1e-6, atol=1e-6)
    # the reset worlds started from zero: their outputs do not depend on the stored hidden
    moved = td.clone()
    moved["actor_gru_hidden"] += 1.0
    with torch.no_grad():
        enc._gru_step(moved, moved["sigma_short"][:, -1])
    same = (moved["actor_gru_out"] - ours["actor_gru_out"]).abs().amax(-1) < 1e-7
    assert same.tolist() == [True, False, True, False, False]


def test_gru_backend_is_checked():
    with pytest.raises(ValueError, match="gru.backend"):
        _policy("gru", gru={"backend": "cudnn"})


def test_zero_state_primer_is_torchrls_primer_without_a_host_read():
    from torchrl.data import Unbounded
    from torchrl.envs import TensorDictPrimer

    from siglona.hostsync import HostReads
    from siglona.modules import ZeroStatePrimer

    spec = {"h": Unbounded(shape=(4, 2, 3))}  # as in an env of 4 worlds, expanded
    theirs = TensorDictPrimer(spec, expand_specs=True, reset_key="_reset")
    ours = ZeroStatePrimer(spec, expand_specs=True, reset_key="_reset")
    stored = torch.randn(4, 2, 3)
    for mask in ([True, False, True, False], [True] * 4):
        td = TensorDict(h=stored, _reset=torch.tensor(mask)[:, None], batch_size=[4])
        ref = theirs._reset_func(td, TensorDict(batch_size=[4]))["h"]
        with HostReads() as reads:
            got = ours._reset_func(td, TensorDict(batch_size=[4]))["h"]
        assert reads.found == []
        torch.testing.assert_close(got, ref, rtol=0, atol=0)
        assert torch.equal(got[~torch.tensor(mask)], stored[~torch.tensor(mask)])
        assert (got[torch.tensor(mask)] == 0).all()
    # no world reset: the stored state stays (TorchRL's primer writes nothing then)
    td = TensorDict(h=stored, _reset=torch.zeros(4, 1, dtype=torch.bool), batch_size=[4])
    assert torch.equal(ours._reset_func(td, TensorDict(batch_size=[4]))["h"], stored)
    assert "h" not in theirs._reset_func(td, TensorDict(batch_size=[4])).keys()
    with HostReads() as reads:
        theirs._reset_func(td, TensorDict(batch_size=[4]))
    assert len(reads.found) == 1  # its _reset.any()
