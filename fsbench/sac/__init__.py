"""Batched SAC: N independent Stable-Baselines3 SAC agents trained together in one process.

:mod:`fsbench.sac.agents` holds the stacked networks, the batched Adam and one SB3 ``SAC.train`` gradient
step for all agents; :mod:`fsbench.sac.trainer` the envs, replay buffers, RNG streams, the SB3 collection
loop and checkpoints; :mod:`fsbench.sac.sb3` the conversions to and from SB3 ``SAC`` objects.
"""

from fsbench.sac.agents import SB3_SAC_DEFAULTS, BatchedSAC, Hyper
from fsbench.sac.trainer import BatchedTrainer

__all__ = ["SB3_SAC_DEFAULTS", "BatchedSAC", "BatchedTrainer", "Hyper"]
