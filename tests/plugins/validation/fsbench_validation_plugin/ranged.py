"""``ranged-config``: a method whose Config declares its range with fsbench's public helper."""

from __future__ import annotations

from dataclasses import dataclass

from fsbench.method import check_config, ranged
from fsbench_validation_plugin import _Zeros


class RangedConfig(_Zeros):
    """Declares the range of its one hyperparameter with fsbench's helper."""

    @dataclass(frozen=True)
    class Config:
        gain: float = ranged(1.0, gt=0, le=10)
        """Output gain (any value in (0, 10])."""

        def __post_init__(self) -> None:
            check_config(self)
