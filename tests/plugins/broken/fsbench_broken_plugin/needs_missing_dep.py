"""A plugin module whose optional dependency is not installed."""

raise ImportError("fsbench_broken_plugin needs the 'libmissing' package (pip install libmissing)")
