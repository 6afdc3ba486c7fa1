"""Do two code trees compute the same bits? A fingerprint of Meta-Learning's pretraining and of the
batched adaptation every reference method's cells go through, to run once per tree.

A grid run in pieces over sessions may move to a newer commit mid-way (for a fix that changes no
number, e.g. resumable pretraining); this is the check that it changes none. It pretrains a small
MAML (60 meta-steps with validation, on :func:`fsbench.testing.make_check_data`'s real-env rollouts),
adapts a copy on each of its two supports through ``adapt_batch`` (the runner's batched path: the same
``fsbench.batched`` engine and Adam as Fine-Tuning, Head-FT, Scratch and Multi-Task) and predicts the
query; it prints the sha256 of the pretrained state and of the predictions::

    PYTHONPATH=OLD:OLD/methods python tools/same_bits.py
    PYTHONPATH=NEW:NEW/methods python tools/same_bits.py     # equal lines: the same bits

(OLD / NEW: checkouts, e.g. ``git worktree add /tmp/old dcc74c8``.) One thread, denormals flushed, as
in a runner worker. Small shapes only: a difference that appears only at the grid's sizes (a kernel
chosen by size) is not covered.
"""

from __future__ import annotations

import copy
import hashlib

import numpy as np
import torch

SMALL = {"meta_batch_size": 16, "meta_shots": (1,), "support_samples": 16, "query_samples": 16,
         "meta_val_trajectories": 2, "meta_val_shots": (1,), "meta_val_tasks": 2, "meta_val_samples": 32,
         "meta_eval_interval": 10, "meta_patience": 30, "meta_iterations": 60}


def main() -> None:
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    from fsbench_methods import MAML

    from fsbench.method import method_config
    from fsbench.testing import make_check_data

    data = make_check_data(shots=3, steps=50)
    method = MAML(method_config(MAML, SMALL))
    method.pretrain(data.ctx)
    state = hashlib.sha256()
    for key, value in method.state_dict().items():
        state.update(key.encode())
        state.update(value.detach().cpu().numpy().tobytes())
    print("pretrained state ", state.hexdigest()[:16], f"({method.meta_curve.steps} meta-steps)")
    copies = [copy.deepcopy(method) for _ in data.supports]
    MAML.adapt_batch(copies, list(data.supports))
    predictions = MAML.predict_batch(copies, [data.query_obs] * len(copies))
    print("predictions      ", hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in predictions))
          .hexdigest()[:16], f"({len(copies)} adapted copies)")


if __name__ == "__main__":
    main()
