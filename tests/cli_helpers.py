"""Helpers shared by the CLI tests (pytest puts tests/ on sys.path)."""

from __future__ import annotations

import sys
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import pytest

from fsbench import registry

PLUGINS = Path(__file__).parent / "plugins"
"""The test plugin distributions (one directory each, see plugins/README.md)."""

from fsbench.cli import main


def cli(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``fsbench ARGS`` in this process: (exit code, stdout, stderr)."""
    try:
        main(list(args))
        code = 0
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


@contextmanager
def plugins_on_path(dirs: Sequence[str], packages: Sequence[str]) -> Iterator[None]:
    """The test plugins in ``dirs`` on ``sys.path`` (spawned workers inherit it) and registered, undone afterwards
    (their modules, named by ``packages``, are dropped so the next module sees a clean registry)."""
    with pytest.MonkeyPatch.context() as mp:
        for d in dirs:
            mp.syspath_prepend(str(PLUGINS / d))
        registry.refresh()
        yield
    for mod in [m for m in sys.modules if m.split(".")[0] in packages]:
        del sys.modules[mod]
    registry.refresh()
