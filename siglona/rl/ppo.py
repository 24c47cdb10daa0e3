"""PPO with TorchRL pieces: ``Collector``, ``ClipPPOLoss`` and a replay buffer sampled without
replacement; GAE as TorchRL's module computes it (for a feed-forward critic written without host
reads, :meth:`PPO._advantages`). The whole algorithm is :meth:`PPO.train`; every hyper-parameter comes from
the ``algo`` config group (paper table 6 defaults in ``conf/algo/ppo.yaml``).
"""

from __future__ import annotations

import contextlib
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from torchrl.envs.utils import ExplorationType
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from siglona.checkpoint import save_checkpoint
from siglona.config import TORCH_COMPILE_MODES, CompiledOrEager


@dataclass
class PPOConfig:
    steps_per_env: int = 8
    num_minibatches: int = 4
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
    print_every: int = 10  # a one-line summary on stdout when no progress bar is shown
    # torch.compile the loss (forward and backward) of each minibatch, and GAE's critic calls (a
    # feed-forward critic, inductor's default mode); the optimiser step stays eager so that
    # learning-rate changes do not recompile. compile_mode None: "reduce-overhead"
    # (CUDA graphs) on CUDA, "default" on CPU. A recurrent (gru) policy compiles with the GRU's
    # scan backend (policy.gru.backend=scan), not with pad. compile None (the default): on for
    # CUDA with a non-recurrent policy (1.87x per SigLoMa PPO iteration on an H200), off for a
    # recurrent one (its compiled loss is not yet timed on a GPU) and on the CPU (no gain there,
    # and about 85 s of compiling).
    compile: bool | None = None
    compile_mode: str | None = None
    # the collector's policy call: torch.compile'd (torchrl's Collector(compile_policy=)) and / or
    # captured as a CUDA graph (Collector(cudagraph_policy=), tensordict's CudaGraphModule)
    compile_policy: bool = False
    cudagraph_policy: bool = False
    # the whole batch (steps_per_env x [policy, env step, partial reset], physics included) captured
    # once as one CUDA graph and replayed (siglona.rl.graphed.GraphedCollector); needs CUDA and
    # env.sync_free_reset=true; the first two batches run eagerly
    cudagraph_rollout: bool = False
    # the update (GAE and every epoch and minibatch) captured once as one CUDA graph and replayed
    # (siglona.rl.update_graph.UpdateGraph): minibatch order drawn on the GPU, the learning rate a GPU
    # tensor; needs CUDA and the compiled loss (torch.compile's default mode then); the first two
    # updates run eagerly
    cudagraph_update: bool = False
    # mixed precision of the update: None (float32; TF32 products per matmul_precision) or "bf16"
    # (the loss's forward under torch.autocast(bfloat16); parameters, Adam, GAE and collection stay
    # float32, and the policy's outputs are cast back to float32). Not for recurrent policies.
    amp: str | None = None

    def __post_init__(self):
        for name in ("steps_per_env", "num_minibatches", "epochs", "max_iterations", "save_every",
                     "log_every"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"algo.{name} must be a positive integer, got {getattr(self, name)}")
        if self.keep_every is not None and int(self.keep_every) <= 0:
            raise ValueError(f"algo.keep_every must be a positive integer or null, got {self.keep_every}")
        for name in ("lr", "desired_kl", "clip_epsilon"):
            if float(getattr(self, name)) <= 0:
                raise ValueError(f"algo.{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1 or not 0 <= self.lmbda <= 1:
            raise ValueError(f"algo.gamma must lie in (0, 1] and algo.lmbda in [0, 1], got "
                             f"{self.gamma}, {self.lmbda}")
        if self.compile not in (None, True, False):
            raise ValueError(f"algo.compile must be true, false or null (on for CUDA), got {self.compile!r}")
        if self.compile_mode not in TORCH_COMPILE_MODES:
            raise ValueError(f"algo.compile_mode must be a torch.compile mode or null, got {self.compile_mode!r}")
        if self.amp not in (None, "bf16"):
            raise ValueError(f"algo.amp must be null or bf16, got {self.amp!r}")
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


class PPO:
    """PPO on a batched TorchRL env.

    Args:
        env: a batched env (batch size [num_envs]) on the training device.
        parts: the policy parts of :func:`siglona.modules.build_policy` (actor, critic, normalizer,
            recurrent flag).
        cfg: :class:`PPOConfig`.
        logger: an object with ``log_scalar(name, value, step)`` (see :mod:`siglona.logging`).
        run_dir: where checkpoints go.
        extra_state: callables ``() -> dict`` and ``(dict) -> None`` for state that must survive a
            resume besides the networks (the curriculum of the loco-manipulation env).
    """

    def __init__(self, env, parts, cfg: PPOConfig, logger=None, run_dir: str | Path = ".",
                 get_extra_state=None, set_extra_state=None, progress: bool = True):
        self.env = env
        self.parts = parts
        self.actor, self.critic = parts.actor, parts.critic
        self.normalizer = parts.normalizer
        self.cfg = cfg
        self.logger = logger
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.get_extra_state = get_extra_state
        self.set_extra_state = set_extra_state
        self.progress = progress
        self.device = env.device
        self.num_envs = int(env.batch_size[0])
        self.frames_per_batch = self.num_envs * cfg.steps_per_env
        self.recurrent = bool(getattr(parts, "recurrent", False))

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
        cuda = torch.device(self.device).type == "cuda"
        dist = torch.distributed
        self.world_size = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        self.rank = dist.get_rank() if self.world_size > 1 else 0
        if cfg.cudagraph_update:
            self._check_update_graph(cuda)
        self._lr = float(cfg.lr)
        # with the update graphed, the learning rate is a tensor on the device that Adam reads there
        # (a float would be frozen into the graph) and the KL rule changes it in place
        self._lr_t = torch.tensor(self._lr, device=self.device) if cfg.cudagraph_update else None
        params = list(self.loss.parameters())
        # one fused kernel for the whole parameter update on CUDA
        self.optim = torch.optim.Adam(params, lr=self._lr if self._lr_t is None else self._lr_t, fused=cuda)
        self._loss_fn = self.loss
        self._mark_step = False
        use_compile = cfg.compile
        if use_compile is None:
            use_compile = cuda and not self.recurrent
        if use_compile:
            pads = [m for net in (self.actor, self.critic) for m in net.modules()
                    if getattr(m, "recurrent_backend", "scan") != "scan"]
            if pads:
                raise ValueError("algo.compile needs policy.gru.backend=scan for a recurrent policy, "
                                 f"the GRU's is {pads[0].recurrent_backend!r} (its sequence splitting "
                                 "has data-dependent shapes)")
            # with the update graphed, the loss's CUDA graph is that one: no graph trees of its own
            mode = cfg.compile_mode or ("reduce-overhead" if cuda and not cfg.cudagraph_update else "default")
            self._loss_fn = torch.compile(self.loss, mode=mode)
            # CUDA-graph trees: each minibatch's forward + backward is one step of the tree
            self._mark_step = mode == "reduce-overhead" and cuda
            if not self.recurrent:
                # GAE's two critic calls over the whole batch, in inductor's default mode (fresh
                # outputs: GAE keeps them); the eager critic's TCN concatenates its taps in
                # separate kernels (2.1 ms of 5.5 in eager GAE at 8192 worlds, H200)
                self._critic_value = CompiledOrEager(self._critic_value_eager, "algo.compile", "GAE critic")
        if cfg.amp is not None and self.recurrent:
            raise ValueError("algo.amp does not support recurrent (gru) policies")
        self._amp = cfg.amp == "bf16"
        if cfg.cudagraph_rollout:
            if cfg.cudagraph_policy:
                raise ValueError("algo.cudagraph_rollout captures the policy with the rollout: leave "
                                 "algo.cudagraph_policy false")
            if self.recurrent:
                raise ValueError("algo.cudagraph_rollout does not support recurrent (gru) policies yet")
            from siglona.rl.graphed import check_graphable

            check_graphable(env)
        if cfg.cudagraph_policy and torch.device(self.device).type != "cuda":
            raise ValueError(f"algo.cudagraph_policy needs a CUDA device, the env is on {self.device}")
        self._compiled_ok = False  # set once the first compiled minibatch ran
        # Rollouts are [num_envs, T]; recurrent policies train on whole per-env sequences.
        if self.recurrent:
            size, self.minibatch = self.num_envs, max(1, self.num_envs // cfg.num_minibatches)
        else:
            size, self.minibatch = self.frames_per_batch, max(1, self.frames_per_batch // cfg.num_minibatches)
        self.buffer = ReplayBuffer(
            storage=LazyTensorStorage(size, device=self.device),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=self.minibatch,
        )
        self.iteration = 0
        self.frames = 0
        self.meta: dict = {}  # strings saved with every checkpoint (resolved config, commit)
        self.update_graph = None
        if cfg.cudagraph_update:
            from siglona.rl.update_graph import UpdateGraph

            self.update_graph = UpdateGraph(self)
        if self.world_size > 1:
            # Same initial weights everywhere: rank 0's.
            for t in list(self.loss.parameters()) + [b for b in self.loss.buffers()]:
                dist.broadcast(t.data, src=0)

    def _check_update_graph(self, cuda: bool) -> None:
        """The errors of ``algo.cudagraph_update``, each naming the option that conflicts."""
        cfg = self.cfg
        if self.recurrent:
            raise ValueError("algo.cudagraph_update does not support recurrent (gru) policies")
        if self.world_size > 1:
            raise ValueError("algo.cudagraph_update does not support distributed training (its gradient "
                             "all-reduce runs outside a graph)")
        if cfg.compile is False:
            raise ValueError("algo.cudagraph_update needs the compiled loss (algo.compile true or null): "
                             "TorchRL's eager loss reads the entropy on the host")
        if cfg.compile_mode not in (None, "default", "max-autotune-no-cudagraphs"):
            raise ValueError(f"algo.cudagraph_update captures the loss in its own graph: algo.compile_mode "
                             f"must be null, default or max-autotune-no-cudagraphs, got {cfg.compile_mode!r}")
        if not cuda:
            raise ValueError(f"algo.cudagraph_update needs a CUDA device, the env is on {self.device}")

    @property
    def lr(self) -> float:
        """Adam's learning rate now (a host read of the device tensor with ``algo.cudagraph_update``)."""
        return float(self._lr_t) if self._lr_t is not None else self._lr

    # -- checkpoints ---------------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "optimizer": self.optim.state_dict(),
            "iteration": self.iteration,
            "frames": self.frames,
            "lr": self.lr,
            "meta": dict(self.meta),
        }
        if self.get_extra_state is not None:
            state["extra"] = self.get_extra_state()
        return state

    def load_state_dict(self, state: dict):
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        if "optimizer" in state:
            self.optim.load_state_dict(state["optimizer"])
        else:  # a stripped checkpoint (siglona.deploy.ship): the optimiser starts afresh
            warnings.warn("the checkpoint holds no optimiser state (a shipped policy?): Adam's moments "
                          "start from zero", stacklevel=2)
        self.iteration = int(state["iteration"])
        self.frames = int(state["frames"])
        self._set_lr(float(state["lr"]))
        if self.set_extra_state is not None and "extra" in state:
            self.set_extra_state(state["extra"])
        elif self.set_extra_state is not None:
            warnings.warn("the checkpoint holds no env state (curriculum statistics, replay store): "
                          "the env's starts afresh", stacklevel=2)

    def save(self, name: str = "checkpoint.pt", extra: dict | None = None) -> Path:
        """Write a checkpoint (rank 0 only when distributed)."""
        if self.rank != 0:
            return self.run_dir / name
        state = self.state_dict()
        if extra:
            state.update(extra)
        path = self.run_dir / name
        save_checkpoint(path, state)
        return path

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
                             cache_enabled=not self.cfg.cudagraph_update)
        with self._recurrent_mode(), amp:
            out = fn(mb)
        total = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            total = total + out["loss_entropy"]
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        return out

    def _loss_backward(self, mb: TensorDictBase) -> TensorDictBase:
        """Loss and gradients of one minibatch, the loss compiled when ``algo.compile`` is on.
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
            warnings.warn(f"algo.compile: the compiled PPO loss failed on its first minibatch "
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
        the next steps in two calls (compiled with the loss under ``algo.compile``), and the
        recursion runs backwards over the T steps (:func:`gae_recursion`), all without a host read.
        TorchRL's GAE module first stacks both halves into one copy of every critic input and vmaps
        the critic over it (with its recursion's padding most likely the six concatenations of 2.6
        ms in an update at 8192 worlds on an H100, thirty-eighth session); it reads the next
        observations for NaN on the host, and its vectorised recursion splits the rows at episode
        ends with data-dependent shapes (five host reads). Same values as the module (a test). A
        recurrent critic goes through the module, which marks the next steps' sequence starts."""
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

    def _update(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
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

    def make_collector(self):
        """The torchrl ``Collector`` of :meth:`train`: one batch of ``steps_per_env`` steps of every
        env per iteration, actions sampled, the policy compiled / CUDA-graphed as configured; with
        ``algo.cudagraph_rollout`` a :class:`siglona.rl.graphed.GraphedCollector` instead."""
        cfg = self.cfg
        if cfg.cudagraph_rollout:
            from siglona.rl.graphed import GraphedCollector

            policy = self.rollout_policy
            if cfg.compile_policy:
                policy = torch.compile(policy)
            return GraphedCollector(self.env, policy, cfg.steps_per_env, ExplorationType.RANDOM)
        return Collector(
            self.env, self.rollout_policy, frames_per_batch=self.frames_per_batch, total_frames=-1,
            device=self.device, exploration_type=ExplorationType.RANDOM, trust_policy=True,
            auto_register_policy_transforms=False,  # siglona appends the policy's primers itself
            track_traj_ids=False,  # unused here, and counting new trajectories reads done.any() on the host each step
            compile_policy=cfg.compile_policy or None,
            cudagraph_policy=cfg.cudagraph_policy,
        )

    def train(self, on_iteration=None):
        """Collect and update until ``max_iterations`` or ``max_minutes``; returns the last logs.

        ``on_iteration(ppo, logs)`` is called after each iteration (for videos, evaluation)."""
        import json
        import sys

        cfg = self.cfg
        self._train_mode(False)  # collection without dropout (the collector's spec probe included)
        collector = self.make_collector()
        if self.iteration == 0 and self.normalizer is not None:
            # Seed the observation statistics from the initial states.
            self.normalizer.update(self.env.reset())
        bar = None
        metrics = open(self.run_dir / "metrics.jsonl", "a")
        if self.progress and sys.stderr.isatty():
            from tqdm.auto import tqdm

            bar = tqdm(total=cfg.max_iterations, initial=self.iteration, unit="it", dynamic_ncols=True)
        start = time.perf_counter()
        t_last = start
        logs: dict = {}
        try:
            for batch in collector:
                if cfg.cudagraph_rollout:  # a replay returns at once: time the GPU's work
                    torch.cuda.synchronize(self.device)
                t_collect = time.perf_counter()
                train_logs = self._update(batch)
                if self.update_graph is not None and self.update_graph.captured:
                    torch.cuda.synchronize(self.device)  # a replay returns at once: the iteration ends with its GPU work
                if self.world_size > 1 and hasattr(getattr(self.env, "base_env", self.env), "sync_distributed"):
                    getattr(self.env, "base_env", self.env).sync_distributed()
                self.iteration += 1
                self.frames += batch.numel() * self.world_size
                now = time.perf_counter()
                if self.iteration % cfg.log_every == 0 or self.iteration >= cfg.max_iterations:
                    logs = {k: float(v) for k, v in train_logs.items()}  # one sync per iteration
                    logs["reward_step_mean"] = float(batch["next", "reward"].mean())
                    if hasattr(self.env, "pop_stats"):
                        logs.update({f"env/{k}": v for k, v in self.env.pop_stats().items()})
                    logs["lr"] = self.lr
                    logs["frames"] = self.frames
                    n = batch.numel() * self.world_size  # env steps of all ranks
                    logs["fps"] = n / max(now - t_last, 1e-9)
                    logs["fps_collect"] = n / max(t_collect - t_last, 1e-9)
                    logs["time_s"] = now - start
                    if self.logger is not None:
                        for k, v in logs.items():
                            self.logger.log_scalar(k, v, step=self.frames)
                    metrics.write(json.dumps({"iteration": self.iteration, **logs}) + "\n")
                    metrics.flush()
                    if bar is not None:
                        bar.set_postfix(r=f"{logs['reward_step_mean']:.3f}", fps=f"{logs['fps']:.0f}")
                    elif self.progress and self.iteration % cfg.print_every == 0:
                        keys = {"env/success_rate": "success_rate", "env/uniform/success_rate": "uniform_success",
                                "env/episode_length_s": "episode_length_s",
                                "env/reward/tracking_lin_vel": "tracking_lin_vel", "env/fall_rate": "fall_rate"}
                        extra = " ".join(f"{name}={logs[k]:.3f}" for k, name in keys.items() if k in logs)
                        print(f"[it {self.iteration} | {self.frames:.3e} frames | {logs['time_s']:.0f}s] "
                              f"r={logs['reward_step_mean']:.4f} fps={logs['fps']:.0f} "
                              f"collect_fps={logs['fps_collect']:.0f} lr={logs['lr']:.1e} {extra}", flush=True)
                t_last = now
                if bar is not None:
                    bar.update(1)
                if self.iteration % cfg.save_every == 0:
                    self.save()
                if cfg.keep_every is not None and self.iteration % cfg.keep_every == 0:
                    self.save(f"checkpoint_it{self.iteration:06d}.pt")
                if on_iteration is not None:
                    on_iteration(self, logs)
                out_of_time = cfg.max_minutes is not None and (now - start) / 60.0 >= cfg.max_minutes
                out_of_time |= cfg.deadline is not None and time.time() >= cfg.deadline
                if self.iteration >= cfg.max_iterations or out_of_time:
                    break
        finally:
            collector.shutdown()
            metrics.close()
            if bar is not None:
                bar.close()
        self.save()
        return logs
