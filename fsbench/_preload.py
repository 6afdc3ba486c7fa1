"""What the fork server of :class:`fsbench.backends.LocalPool` imports once, so that workers forked from it
start without importing them again (see :func:`fsbench.backends.worker_context`).

Only libraries and ``fsbench`` itself (its package import registers the variant envs with Gymnasium,
the same registrations every worker makes), no module with per-run state (the method registry and its
plugins, the sandbox's audit hook): a worker imports those itself, from the driver's ``sys.path``. The server never runs a kernel, so no
thread pool exists when it forks. BLAS / OpenMP libraries read their thread counts when they load: they
load here with one thread each, as every worker runs them (:func:`fsbench.backends.one_thread_per_worker`);
``MKL_CBWR`` is set before torch loads, as ``import fsbench`` sets it (see ``fsbench/__init__.py``).
"""

from __future__ import annotations

import os

from fsbench.backends import BLAS_THREAD_VARIABLES

for _name in BLAS_THREAD_VARIABLES:
    os.environ[_name] = "1"
os.environ.setdefault("MKL_CBWR", "AUTO,STRICT")

import numpy  # noqa: F401
import torch

try:  # the first ``torch.optim`` optimizer a process builds imports TorchDynamo (its ``_disable_dynamo``
    # wrapper): ~1.8 s on the slower 2-core machine, paid by every worker that adapts or trains
    # (``python -c "import torch; torch.optim.Adam([torch.zeros(1, requires_grad=True)])"``)
    import torch._dynamo  # noqa: F401
except ImportError:  # a torch without it: its optimizers do not import it either
    pass

try:
    import gymnasium  # noqa: F401
    import mujoco  # noqa: F401
except ImportError:  # a method-only install without the simulator: the workers import what they need
    pass
