"""Data-parallel PPO with real torch.distributed (gloo, 2 CPU processes)."""

import sys
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

sys.path.insert(0, str(Path(__file__).parent))

POLICY = {"encoder": "flat", "distribution": "normal", "actor_hidden": [32], "critic_hidden": [32],
          "obs_keys": {"flat": ["policy_obs"], "critic": ["critic_obs"]}}


def _batch(rank: int):
    """The rollout rank ``rank`` trains on, reproducible in any process."""
    from test_training import PointMass

    from siglona.modules import build_policy

    torch.manual_seed(0)
    env = PointMass(n=8, seed=10 + rank)
    parts = build_policy(POLICY, env.action_spec, observation_spec=env.observation_spec)
    torch.manual_seed(100 + rank)
    with torch.no_grad():
        return env.rollout(6, parts.actor, break_when_any_done=False, auto_reset=True)


def _ppo(env_n: int, shift: float = 0.0):
    from test_training import PointMass

    from siglona.modules import build_policy
    from siglona.rl.ppo import PPO, PPOConfig

    torch.manual_seed(0)
    env = PointMass(n=env_n)
    parts = build_policy(POLICY, env.action_spec, observation_spec=env.observation_spec)
    with torch.no_grad():  # another initialisation than the other ranks'
        for p in parts.actor.parameters():
            p.add_(shift)
    cfg = PPOConfig(steps_per_env=6, minibatch_size=96, epochs=1, normalize_advantage=False, lr=1e-2,
                    max_grad_norm=0.5)
    return PPO(parts, cfg, env_n, "cpu"), parts


def _worker(rank, world, tmp):
    dist.init_process_group("gloo", init_method=f"file://{tmp}/pg", rank=rank, world_size=world)
    torch.set_num_threads(1)
    # rank 1 starts from other weights: PPO broadcasts rank 0's when it is built
    ppo, _ = _ppo(8, shift=1.0 if rank == 1 else 0.0)
    assert ppo.world_size == 2
    ppo.update(_batch(rank))
    torch.save({"actor": ppo.actor.state_dict(), "critic": ppo.critic.state_dict()}, f"{tmp}/rank{rank}.pt")
    from siglona.rl.trainer import close_distributed

    close_distributed()


def test_two_ranks_equal_one_process_on_the_union(tmp_path):
    mp.spawn(_worker, args=(2, str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    ref_ppo, _ = _ppo(16)
    union = torch.cat([_batch(0), _batch(1)], dim=0)
    ref_ppo.update(union)
    ref = {"actor": ref_ppo.actor.state_dict(), "critic": ref_ppo.critic.state_dict()}
    init, _ = _ppo(16)
    moved = False
    for net in ("actor", "critic"):
        for k, v in ref[net].items():
            torch.testing.assert_close(r0[net][k], r1[net][k], rtol=0, atol=0)  # identical ranks
            torch.testing.assert_close(r0[net][k], v, rtol=1e-5, atol=1e-6)     # = the union update
            moved |= not torch.equal(v, init.actor.state_dict().get(k, v)) if net == "actor" else False
    assert moved  # the update changed the weights
