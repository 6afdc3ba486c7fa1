"""fsbench's five reference methods, shipped as a plugin distribution like any third-party method.

Registered under the ``fsbench.methods`` entry-point group (see ``methods/pyproject.toml``) and built
only on fsbench's public API. All five share one network and one adaptation routine
(:class:`~fsbench_methods.common.PolicyMethod`); they differ only in ``pretrain``. Beside them,
``mean`` (:class:`~fsbench_methods.mean.MeanAction`) is the trivial floor: the support's mean action, and
``linear`` (:class:`~fsbench_methods.linear.LinearPolicy`) the linear one: least squares from observation to
action on the support. (``linear`` was added in 0.2.0's tree without a version bump: it changes no other
method, and the version is part of every method's config hash, so a bump would orphan the reference cells.)
"""

from __future__ import annotations

from fsbench_methods.common import AdaptationConfig, PolicyMethod
from fsbench_methods.finetune import FineTuning, HeadFineTuning
from fsbench_methods.linear import LinearPolicy
from fsbench_methods.maml import MAML
from fsbench_methods.mean import MeanAction
from fsbench_methods.multitask import MultiTask
from fsbench_methods.scratch import Scratch

__version__ = "0.2.0"

__all__ = ["MAML", "AdaptationConfig", "FineTuning", "HeadFineTuning", "LinearPolicy", "MeanAction", "MultiTask", "PolicyMethod", "Scratch"]
