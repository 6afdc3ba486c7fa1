"""Regression-gate profiles (``<name>.toml``): subsets of a suite's grid that :mod:`fsbench.gate` runs."""
