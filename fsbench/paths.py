"""Where fsbench keeps data: the data home (built suites, caches) and the data shipped in the package.

``FSBENCH_HOME`` overrides the data home; otherwise it is the user's cache dir (``platformdirs``),
e.g. ``~/.cache/fsbench`` on Linux. Shipped suites live in ``fsbench/shipped/`` and are found without
any configuration.
"""

from __future__ import annotations

import os
from pathlib import Path


def data_home() -> Path:
    """The directory fsbench writes built data and caches to (``$FSBENCH_HOME`` if set)."""
    env = os.environ.get("FSBENCH_HOME")
    if env:
        return Path(env).expanduser()
    import platformdirs

    return Path(platformdirs.user_cache_dir("fsbench"))


def shipped_dir() -> Path:
    """The package's own data directory (suites built by the maintainers and committed)."""
    return Path(__file__).parent / "shipped"
