"""PPO, the algorithm: TorchRL's ``ClipPPOLoss``, GAE and a replay buffer sampled without
replacement, the update over epochs and minibatches, and the KL-adaptive learning-rate rule.

It knows nothing of the env or the task: :class:`siglona.rl.trainer.Trainer` collects the batches,
calls :meth:`PPO.update` once per iteration, logs and checkpoints. Every hyper-parameter comes from
the ``algo`` config group (paper table 6 defaults in ``conf/algo/ppo.yaml``); how fast the update
runs (compiled loss, one CUDA graph, bf16) comes from the speed plan (:mod:`siglona.speed`).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from siglona.config import CompiledOrEager, ConfigError
from siglona.speed import EAGER, SpeedPlan


@dataclass
class PPOConfig:
    steps_per_env: int = 8
    # samples per gradient step, over all processes (paper table 6: 8192, a quarter of 4096 envs x
    # 8 steps): the gradient steps per sample stay the paper's at any env.num_envs; a smaller
    # batch is one minibatch
    minibatch_size: int = 8192
    epochs: int = 5
    lr: float = 3.0e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.01
    critic_coeff: float = 1.0
    loss_critic_type: str = "l2"
    clip_value: float | None = 0.2
    normalize_advantage: bool = True
    max_grad_norm: float = 1.0
    kl_adaptive: bool = False
    desired_kl: float = 0.01
    lr_min: float = 1.0e-5
    lr_max: float = 1.0e-2
    max_iterations: int = 10000
    max_minutes: float | None = None
    deadline: float | None = None  # stop at this Unix time (a job's wall-clock limit)
    save_every: int = 100
    # also keep checkpoint_it<iteration>.pt every keep_every iterations (None: only the latest),
    # so that runs of unequal speed can be compared at the same env-step budget
    keep_every: int | None = None
    log_every: int = 1
    print_every: int = 10  # a one-line summary on stdout every print_every iterations when no progress bar is shown

    def __post_init__(self):
        for name in ("steps_per_env", "minibatch_size", "epochs", "max_iterations", "save_every",
                     "log_every", "print_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"algo.{name} must be a positive integer, got {value!r}")
        if self.keep_every is not None and (not isinstance(self.keep_every, int) or self.keep_every <= 0):
            raise ValueError(f"algo.keep_every must be a positive integer or null, got {self.keep_every!r}")
        for name in ("lr", "desired_kl", "clip_epsilon", "max_grad_norm", "critic_coeff", "lr_min", "lr_max"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"algo.{name} must be a positive number, got {value!r}")
        if not isinstance(self.entropy_coeff, (int, float)) or not 0 <= self.entropy_coeff < math.inf:
            raise ValueError(f"algo.entropy_coeff must be a number >= 0, got {self.entropy_coeff!r}")
        if self.clip_value is not None and (not isinstance(self.clip_value, (int, float)) or self.clip_value <= 0):
            raise ValueError(f"algo.clip_value must be a positive number or null, got {self.clip_value!r}")
        if not self.lr_min <= self.lr <= self.lr_max:
            raise ValueError(f"algo.lr must lie in [algo.lr_min, algo.lr_max], got {self.lr} outside "
                             f"[{self.lr_min}, {self.lr_max}]")
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError(f"algo.gamma must lie in (0, 1] and algo.lmbda in [0, 1], got "
                             f"{self.gamma}, {self.lmbda}")
        for name in ("max_minutes", "deadline"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, (int, float)) or value <= 0):
                raise ValueError(f"algo.{name} must be a positive number or null, got {value!r}")
        if self.loss_critic_type not in ("l1", "l2", "smooth_l1"):
            raise ValueError(f"algo.loss_critic_type must be l1, l2 or smooth_l1, got {self.loss_critic_type!r}")


def gae_recursion(gamma: float, lmbda: float, value: torch.Tensor, next_value: torch.Tensor,
                  reward: torch.Tensor, done: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
    """Generalised advantage estimates of rows ``[*B, T, 1]`` (time second to last), backwards over
    the ``T`` steps: ``delta_t = r_t + gamma (1 - terminated_t) V(s'_t) - V(s_t)`` and ``A_t = delta_t
    + gamma lmbda (1 - done_t) A_{t+1}``, so a time-out (done, not terminated) bootstraps from the
    next state's value and no advantage crosses an episode end (TorchRL's GAE, written without the
    data-dependent splits of its vectorised form: no host read)."""
    not_term = (~terminated).to(value.dtype)
    not_done = (~done).to(value.dtype)
    delta = reward + gamma * not_term * next_value - value
    steps, acc = [], torch.zeros_like(delta[..., 0, :])
    for t in range(delta.shape[-2] - 1, -1, -1):
        acc = delta[..., t, :] + gamma * lmbda * not_done[..., t, :] * acc
        steps.append(acc)
    return torch.stack(steps[::-1], dim=-2)


def minibatch_rows(cfg: PPOConfig, num_envs: int, world_size: int = 1, recurrent: bool = False) -> tuple[int, int]:
    """(rows of one batch, rows of one minibatch) on each of ``world_size`` processes: samples, or
    whole env sequences of ``steps_per_env`` samples for a recurrent policy. ``minibatch_size``
    counts the samples of one gradient step over all processes, each process taking an equal
    share; a batch smaller than its share is one minibatch. A share that does not split the batch
    evenly is a ConfigError naming the key: the sampler would drop the rest in every epoch."""
    mb, steps = cfg.minibatch_size, cfg.steps_per_env
    frames = num_envs * steps
    unit = steps if recurrent else 1
    size = frames // unit
    where = (f"algo.minibatch_size={mb} over {world_size} process(es), each with a batch of env.num_envs x "
             f"algo.steps_per_env = {num_envs} x {steps} = {frames} samples")
    if mb >= world_size * frames:
        return size, size
    if mb % world_size:
        raise ConfigError(f"{where}: it must be a multiple of the number of processes")
    share = mb // world_size
    if share % unit:
        raise ConfigError(f"{where}: a recurrent policy trains on whole env sequences, so each "
                          f"process's share ({share}) must be a multiple of algo.steps_per_env")
    rows = share // unit
    if size % rows:
        fit = next(r for r in range(rows, 0, -1) if size % r == 0) * unit * world_size
        raise ConfigError(f"{where}: each process's share ({share} samples) must divide its batch; "
                          f"the nearest smaller size that does is algo.minibatch_size={fit}")
    return size, rows


class PPO:
    """PPO's update of a policy from batches ``[num_envs, steps_per_env]`` of a batched env.

    Args:
        parts: the policy parts of :func:`siglona.modules.build_policy` (actor, critic, normalizer,
            recurrent flag), on ``device``.
        cfg: :class:`PPOConfig`.
        num_envs: worlds per batch.
        device: the training device.
        speed: the speed plan's update parts (``compile_loss``, ``cudagraph_update``, ``bf16``).
    """

    def __init__(self, parts, cfg: PPOConfig, num_envs: int, device, speed: SpeedPlan = EAGER):
        self.parts = parts
        self.actor, self.critic = parts.actor, parts.critic
        self.normalizer = parts.normalizer
        self.cfg = cfg
        self.speed = speed
        self.device = torch.device(device)
        self.num_envs = int(num_envs)
        self.frames_per_batch = self.num_envs * cfg.steps_per_env
        self.recurrent = bool(getattr(parts, "recurrent", False))
        cuda = self.device.type == "cuda"
        self._check_speed(speed, cuda)

        self.loss = ClipPPOLoss(
            self.actor, self.critic, clip_epsilon=cfg.clip_epsilon, entropy_bonus=cfg.entropy_coeff > 0,
            entropy_coeff=cfg.entropy_coeff, critic_coeff=cfg.critic_coeff,
            loss_critic_type=cfg.loss_critic_type, normalize_advantage=cfg.normalize_advantage,
            clip_value=cfg.clip_value,
        )
        # torchrl keeps clip_value as a tensor buffer and branches on it (`if self.clip_value:`):
        # three host syncs per minibatch eagerly, three graph breaks compiled. As a Python float
        # it gives the same loss.
        if isinstance(getattr(self.loss, "clip_value", None), torch.Tensor):
            delattr(self.loss, "clip_value")  # the buffer
            self.loss.clip_value = float(cfg.clip_value)
        # TorchRL's GAE module: its keys, and the advantages of a recurrent critic (see _advantages)
        self.gae = GAE(gamma=cfg.gamma, lmbda=cfg.lmbda, value_network=self.critic, average_gae=False,
                       deactivate_vmap=self.recurrent)
        self.rollout_policy = getattr(parts, "rollout_policy", None) or self.actor
        dist = torch.distributed
        self.world_size = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        if speed.cudagraph_update and self.world_size > 1:
            raise ValueError("the speed plan's cudagraph_update does not support several processes (the gradient "
                             "all-reduce runs outside a graph); resolve_speed leaves it off there")
        self._lr = float(cfg.lr)
        # with the update graphed, the learning rate is a tensor on the device that Adam reads there
        # (a float would be frozen into the graph) and the KL rule changes it in place
        self._lr_t = torch.tensor(self._lr, device=self.device) if speed.cudagraph_update else None
        params = list(self.loss.parameters())
        # one fused kernel for the whole parameter update on CUDA
        self.optim = torch.optim.Adam(params, lr=self._lr if self._lr_t is None else self._lr_t, fused=cuda)
        self._loss_fn = self.loss
        self._mark_step = False
        if speed.compile_loss:
            # with the update graphed, the loss's CUDA graph is that one: no graph trees of its own
            mode = "reduce-overhead" if cuda and not speed.cudagraph_update else "default"
            self._loss_fn = torch.compile(self.loss, mode=mode)
            # CUDA-graph trees: each minibatch's forward + backward is one step of the tree
            self._mark_step = mode == "reduce-overhead"
            # GAE's two critic calls over the whole batch, in inductor's default mode (fresh
            # outputs: GAE keeps them); the eager critic's TCN concatenates its taps in separate kernels
            self._critic_value = CompiledOrEager(self._critic_value_eager, "speed=auto", "GAE critic")
        self._amp = speed.bf16
        self._compiled_ok = False  # set once the first compiled minibatch ran
        # Rollouts are [num_envs, T]; recurrent policies train on whole per-env sequences.
        size, self.minibatch = minibatch_rows(cfg, self.num_envs, self.world_size, self.recurrent)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(size, device=self.device),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=self.minibatch,
        )
        self.update_graph = None
        if speed.cudagraph_update:
            from siglona.rl.update_graph import UpdateGraph

            self.update_graph = UpdateGraph(self)
        if self.world_size > 1:
            # Same initial weights everywhere: rank 0's.
            for t in list(self.loss.parameters()) + [b for b in self.loss.buffers()]:
                dist.broadcast(t.data, src=0)

    def _check_speed(self, speed: SpeedPlan, cuda: bool) -> None:
        """The errors of the plan's update parts for this policy and device (resolve_speed gives
        none of them)."""
        if (speed.compile_loss or speed.cudagraph_update or speed.bf16) and self.recurrent:
            raise ValueError(f"the speed plan's update parts ({speed.summary()}) are for feed-forward policies; "
                             "resolve_speed leaves them off for a recurrent one")
        if speed.cudagraph_update and not cuda:
            raise ValueError(f"the speed plan's cudagraph_update needs a CUDA device, training is on {self.device}")

    @property
    def lr(self) -> float:
        """Adam's learning rate now (a host read of the device tensor when the update is graphed)."""
        return float(self._lr_t) if self._lr_t is not None else self._lr

    # -- the algorithm -------------------------------------------------------------------------
    def _set_lr(self, lr: float):
        self._lr = float(lr)
        if self._lr_t is not None:
            self._lr_t.fill_(self._lr)
        for group in self.optim.param_groups:  # the tensor again after a loaded optimiser state
            group["lr"] = self._lr if self._lr_t is None else self._lr_t

    def _adapt_lr(self, kl: torch.Tensor):
        """The KL-adaptive rule after a minibatch (rsl_rl's): the rate / 1.5 (at least ``lr_min``)
        when the mean KL exceeds twice ``desired_kl``, x 1.5 (at most ``lr_max``) when it lies in
        (0, desired_kl / 2). With the learning rate on the device the rule runs there, else on the
        host (one read of the KL per minibatch)."""
        cfg = self.cfg
        kl_t = kl.detach().float().mean()
        if self.world_size > 1:  # every rank takes the same learning-rate decision
            torch.distributed.all_reduce(kl_t)
            kl_t = kl_t / self.world_size
        if self._lr_t is not None:
            lr = self._lr_t
            down = torch.clamp(lr / 1.5, min=cfg.lr_min)
            up = torch.clamp(lr * 1.5, max=cfg.lr_max)
            small = (kl_t > 0.0) & (kl_t < 0.5 * cfg.desired_kl)
            lr.copy_(torch.where(kl_t > 2.0 * cfg.desired_kl, down, torch.where(small, up, lr)))
            return
        kl_f = float(kl_t)
        if kl_f > 2.0 * cfg.desired_kl:
            self._set_lr(max(cfg.lr_min, self._lr / 1.5))
        elif 0.0 < kl_f < 0.5 * cfg.desired_kl:
            self._set_lr(min(cfg.lr_max, self._lr * 1.5))

    def _allreduce_grads(self):
        """Average the gradients over ranks in one flat all-reduce (DDP's result, explicitly)."""
        params = [p for p in self.loss.parameters() if p.requires_grad]
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        torch.distributed.all_reduce(flat)
        flat /= self.world_size
        offset = 0
        for p, g in zip(params, grads):
            n = g.numel()
            p.grad = flat[offset:offset + n].view_as(p).clone()
            offset += n

    def _train_mode(self, mode: bool) -> None:
        """Train (dropout on) or eval mode for the networks themselves: torchrl's loss module keeps
        the actor and critic outside its children, so ``self.loss.train()`` alone leaves them as
        they are."""
        for net in (self.loss, self.actor, self.critic, self.rollout_policy):
            net.train(mode)

    def _recurrent_mode(self):
        from torchrl.modules import set_recurrent_mode

        return set_recurrent_mode(True) if self.recurrent else contextlib.nullcontext()

    def _backward(self, fn, mb: TensorDictBase) -> TensorDictBase:
        # no cache of cast weights when the update is a CUDA graph: a graph must not keep tensors
        # that autocast would cast again after the optimiser step
        amp = torch.autocast(torch.device(self.device).type, dtype=torch.bfloat16, enabled=self._amp,
                             cache_enabled=not self.speed.cudagraph_update)
        with self._recurrent_mode(), amp:
            out = fn(mb)
        total = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            total = total + out["loss_entropy"]
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        return out

    def _loss_backward(self, mb: TensorDictBase) -> TensorDictBase:
        """Loss and gradients of one minibatch, the loss compiled when the speed plan says so.
        If the compiled loss fails on its first minibatch (an op or backend this machine's
        compiler cannot handle), training goes on with the eager loss after one warning that
        names the error."""
        if self._mark_step:
            torch.compiler.cudagraph_mark_step_begin()
        if self._compiled_ok or self._loss_fn is self.loss:
            return self._backward(self._loss_fn, mb)
        try:
            out = self._backward(self._loss_fn, mb)
        except Exception as err:  # noqa: BLE001 - any compiler failure: say it, then run eagerly
            warnings.warn(f"speed=auto: the compiled PPO loss failed on its first minibatch "
                          f"({type(err).__name__}: {str(err)[:300]}); continuing with the eager loss")
            self._loss_fn, self._mark_step = self.loss, False
            return self._backward(self.loss, mb)
        self._compiled_ok = True
        return out

    def _minibatch_keys(self) -> list:
        """What the loss reads of a minibatch once GAE has run: the actor's and the critic's inputs
        at the step (observations, recurrent states), the action and its log-probability, the
        advantage, the value target and the old value. The rest of a batch (the next step's
        observations, the policy's own outputs, the transforms' bookkeeping) stays out of the
        replay buffer, where every key is copied in once and gathered in every minibatch."""
        tk = self.loss.tensor_keys
        keys = [k for k in self.loss.in_keys if not (isinstance(k, tuple) and k[0] == "next")]
        return list(dict.fromkeys(keys + [tk.advantage, tk.value_target, tk.value]))

    def _advantages(self, batch: TensorDictBase) -> None:
        """GAE over ``batch`` [num_envs, T]: writes the state values of the steps and of the next
        steps, the advantages and the value targets. A feed-forward critic runs on the steps and on
        the next steps in two calls (compiled with the loss when the plan compiles it), and the
        recursion runs backwards over the T steps (:func:`gae_recursion`), all without a host read:
        TorchRL's GAE module stacks both halves into one copy of every critic input, reads the next
        observations for NaN on the host, and its vectorised recursion splits the rows at episode
        ends with data-dependent shapes. Same values as the module (a test). A recurrent critic goes
        through the module, which marks the next steps' sequence starts."""
        if self.recurrent:
            self.gae(batch)
            return
        keys, nxt = self.gae.tensor_keys, batch["next"]
        value = self._critic_value(batch)
        next_value = self._critic_value(nxt)
        advantage = gae_recursion(self.cfg.gamma, self.cfg.lmbda, value, next_value, nxt[keys.reward],
                                  nxt[keys.done], nxt[keys.terminated])
        batch.set(keys.value, value)
        batch.set(("next", keys.value), next_value)
        batch.set(keys.advantage, advantage)
        batch.set(keys.value_target, advantage + value)

    def _critic_value_eager(self, td: TensorDictBase) -> torch.Tensor:
        """The critic's state values of ``td`` (its inputs only, so nothing of the critic's
        intermediates is written back); ``self._critic_value`` is this, compiled with the loss."""
        return self.critic(td.select(*self.critic.in_keys))[self.gae.tensor_keys.value]

    _critic_value = _critic_value_eager

    def _sgd_step(self, mb: TensorDictBase, sums: dict) -> None:
        """One minibatch: loss and gradients, the gradients' all-reduce (distributed), their clip,
        Adam's step, the KL-adaptive learning rate; adds the logged values to ``sums``."""
        cfg = self.cfg
        out = self._loss_backward(mb)
        if self.world_size > 1:
            self._allreduce_grads()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.loss.parameters(), cfg.max_grad_norm)
        self.optim.step()
        if cfg.kl_adaptive and "kl_approx" in out.keys():
            self._adapt_lr(out["kl_approx"])
        for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "kl_approx",
                    "clip_fraction", "ESS"):
            if key in out.keys():
                sums[key] = sums.get(key, 0.0) + out[key].detach().float().mean()
        sums["grad_norm"] = sums.get("grad_norm", 0.0) + grad_norm.detach()

    def update(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """GAE, then epochs x minibatches of ClipPPOLoss. Dropout is active in the minibatches
        (train mode) and off in collection and GAE; the observation statistics are updated after
        the epochs, so the first epoch's ratio starts at 1 up to the dropout's perturbation."""
        cfg = self.cfg
        collected = batch
        if self.update_graph is not None:  # GAE and the minibatches, as one replay once captured
            sums, count, batch = self.update_graph.run(batch)
        else:
            self._train_mode(False)
            with torch.no_grad(), self._recurrent_mode():
                self._advantages(batch)
            self._train_mode(True)
            data = batch if self.recurrent else batch.reshape(-1)
            data = data.select(*self._minibatch_keys(), strict=False)
            self.buffer.empty()
            self.buffer.extend(data)
            sums, count = {}, 0
            for _ in range(cfg.epochs):
                for _ in range(len(self.buffer) // self.minibatch):
                    self._sgd_step(self.buffer.sample(), sums)
                    count += 1
        if self.normalizer is not None:
            self.normalizer.update(collected)
        self._train_mode(False)
        logs = {k: v / max(count, 1) for k, v in sums.items()}
        logs["advantage_std"] = batch["advantage"].std()
        logs["value_target_mean"] = batch["value_target"].mean()
        return logs

    # -- state ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """The networks, Adam's state and the learning rate."""
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "optimizer": self.optim.state_dict(), "lr": self.lr}

    def load_state_dict(self, state: dict, lr: float | None = None) -> None:
        """Networks and Adam's state of ``state``; the learning rate ``lr`` if given, else the
        checkpoint's."""
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if "optimizer" in state:
            self.optim.load_state_dict(state["optimizer"])
        else:  # a stripped checkpoint (siglona.deploy.ship): the optimiser starts afresh
            warnings.warn("the checkpoint holds no optimiser state (a shipped policy?): Adam's moments "
                          "start from zero", stacklevel=2)
        self._set_lr(float(state["lr"]) if lr is None else float(lr))

