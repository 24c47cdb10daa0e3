"""Speed plans of the tests (siglona.speed): what ``speed=auto`` runs on a CPU test machine when
its CPU-capable parts are forced on, and single parts of it on top of the eager plan."""

from siglona.speed import EAGER, FULL

# auto's plan on a GPU without the parts that need one (the CUDA graphs of the physics, the
# collection and the update; bf16 products): every part that also runs on a CPU, on. resolve_speed
# gives EAGER on a CPU, so this is built by hand to compare the two modes there.
AUTO_ON_CPU = FULL.replace(physics_graph=False, cudagraph_rollout=False, cudagraph_update=False, bf16=False)

# partial resets without host reads, everything else eager
SYNC_FREE = EAGER.replace(sync_free_reset=True)

__all__ = ["AUTO_ON_CPU", "EAGER", "FULL", "SYNC_FREE"]
