"""The integrity guard of worker processes: a Python audit hook (PEP 578) that refuses plugin code's
opens of what a method must not see (query trajectories, other variants' files, the results store).

**How it works.** :func:`enforcing` installs one audit hook per process (``sys.addaudithook``; a hook
cannot be removed, so it stays and its *policy* is switched) and sets a :class:`Policy`: the paths
plugin code may not touch (the data home's suites, the store roots, the pretraining cache, the results
store) and the few it may (the task's own ``cache_dir``). The policy is only *active* while control is
inside plugin code: the runner wraps every call into a method (importing its module, constructing it,
``pretrain``, deep-copying the pretrained state, ``adapt``, ``predict``) in :func:`plugin_code`, and
the harness's own reads that a method triggers through its context (``ctx.training_tasks()``,
``ctx.base_policy()``) run in :func:`harness_code`, which suspends it. Everything a method is given
is therefore read by the harness; anything else under those paths that plugin code opens raises
:class:`IntegrityError` ("integrity: method tried to open <path>") at the ``open``. The attempt is
also remembered, so a method that catches the error still fails its cell when control comes back.

Checked events (with every path argument resolved through symlinks against the working directory):
``open`` (``open``, ``io.open``, ``os.open``, ``pathlib``, ``numpy.load``, ``torch.load``...),
``os.listdir``, ``os.scandir``, ``glob.glob``, ``os.rename``/``os.replace``, ``os.link``,
``os.symlink``, ``os.remove``, ``os.rmdir``, ``os.truncate``, ``os.chmod``, ``os.utime``,
``shutil.copyfile``/``copytree``/``rmtree``/``move`` and ``sqlite3.connect``.

**What it does not stop.** Audit hooks are a tripwire for honest mistakes and casual snooping, not a
sandbox (PEP 578 says so too): code that means to get past them can. In particular: native code that
opens files itself (C extensions, Rust readers such as safetensors' ``safe_open``, ``ctypes`` calls
to libc ``open``); subprocesses (``subprocess``, ``os.system``, ``os.fork``: the child has no hook
unless it is Python that installs one); file descriptors opened before plugin code ran (inherited or
left open by the harness) and ``os.open(..., dir_fd=)`` relative to such a descriptor; hard links
made outside plugin code; threads a method starts that open files after its call has returned; code
run while the policy is off (``__setstate__`` when the cached pretrained state is loaded, or code
that switches this module's state itself); metadata reads without an audit event (``os.stat``,
``os.path.exists``). It runs in the runner's worker processes only, never in the driver or in a
method author's own process (the pytest plugin's ``fsbench_task`` calls the same task functions with
no policy, so nothing is refused there).
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

_EVENTS: dict[str, tuple[int, ...]] = {
    "open": (0,),
    "os.listdir": (0,),
    "os.scandir": (0,),
    "glob.glob": (0,),
    "glob.glob/2": (0, 2),
    "os.rename": (0, 1),
    "os.link": (0, 1),
    "os.symlink": (0, 1),
    "os.remove": (0,),
    "os.rmdir": (0,),
    "os.truncate": (0,),
    "os.chmod": (0,),
    "os.utime": (0,),
    "shutil.copyfile": (0, 1),
    "shutil.copytree": (0, 1),
    "shutil.rmtree": (0,),
    "shutil.move": (0, 1),
    "sqlite3.connect": (0,),
}
"""Audit events that name a path, and which of their arguments are paths."""


class IntegrityError(PermissionError):
    """Plugin code tried to open a file it must not see; the cell records it as an integrity error."""


@dataclass(frozen=True)
class Policy:
    """What plugin code may not open while it runs (picklable: it travels with each worker task).

    ``deny`` are directories (everything below them) and ``deny_files`` files, each also matching
    names that extend it (``results.sqlite`` covers ``results.sqlite-wal`` and ``-journal``);
    ``allow`` are directories carved out of ``deny`` (the task's own cache directory).
    """

    deny: tuple[str, ...] = ()
    deny_files: tuple[str, ...] = ()
    allow: tuple[str, ...] = ()

    def resolved(self) -> _Resolved:
        """The policy with every path resolved on this machine (symlinks followed)."""
        return _Resolved(tuple(_real(p) for p in self.deny), tuple(_real(p) for p in self.deny_files),
                         tuple(_real(p) for p in self.allow))


@dataclass(frozen=True)
class _Resolved:
    deny: tuple[str, ...]
    deny_files: tuple[str, ...]
    allow: tuple[str, ...]

    def refuses(self, path: str) -> bool:
        if any(_under(path, a) for a in self.allow):
            return False
        return any(_under(path, d) for d in self.deny) or any(path.startswith(f) for f in self.deny_files)


def _real(path: str) -> str:
    return os.path.realpath(os.path.abspath(path))


def _under(path: str, root: str) -> bool:
    return path == root or path.startswith(root.rstrip(os.sep) + os.sep)


class _State(threading.local):
    busy = False


_installed = False
_policy: _Resolved | None = None
"""The policy of the task this worker is running (set by :func:`enforcing`)."""
_active: _Resolved | None = None
"""``_policy`` while control is inside plugin code, else None (what the hook checks)."""
_violations: list[str] = []
_local = _State()


def _path_arg(value: Any) -> str | None:
    if isinstance(value, int) or value is None:  # a file descriptor: opened earlier, checked then
        return None
    try:
        path = os.fsdecode(os.fspath(value))
    except TypeError:
        return None
    return _real(path)


def _hook(event: str, args: tuple[Any, ...]) -> None:
    policy = _active
    if policy is None:  # the common case, kept to two lookups: the hook sees every audit event
        return
    positions = _EVENTS.get(event)
    if positions is None or _local.busy:
        return
    _local.busy = True  # realpath below must not re-enter the hook
    try:
        for i in positions:
            path = _path_arg(args[i]) if i < len(args) else None
            if path is not None and policy.refuses(path):
                how = "" if event == "open" else f" ({event})"
                message = f"integrity: method tried to open {path}{how}, which plugin code may not read"
                _violations.append(message)
                raise IntegrityError(message)
    finally:
        _local.busy = False


def install() -> None:
    """Install the audit hook in this process (idempotent; it can never be removed, only switched off)."""
    global _installed
    if not _installed:
        sys.addaudithook(_hook)
        _installed = True


@contextmanager
def enforcing(policy: Policy | None) -> Iterator[None]:
    """Run a worker task under ``policy``: :func:`plugin_code` blocks inside it apply it (None: nothing)."""
    global _policy
    if policy is not None:
        install()
    previous, _policy = _policy, None if policy is None else policy.resolved()
    try:
        yield
    finally:
        _policy = previous


@contextmanager
def plugin_code() -> Iterator[None]:
    """Mark a call into a method: the task's policy is active inside (no-op without one).

    Raises :class:`IntegrityError` on leaving when plugin code attempted a refused open, even if it
    caught the error itself.
    """
    global _active
    if _policy is None:
        yield
        return
    outer, _active = _active, _policy
    mark = len(_violations)
    try:
        yield
    except IntegrityError:
        raise
    except BaseException as exc:
        if len(_violations) > mark:
            raise IntegrityError(_violations[mark]) from exc
        raise
    finally:
        _active = outer
        attempted = _violations[mark:]
        del _violations[mark:]
    if attempted:
        raise IntegrityError(attempted[0])


@contextmanager
def harness_code() -> Iterator[None]:
    """Suspend the policy for the harness's own reads made on a method's behalf (its context's loaders)."""
    global _active
    outer, _active = _active, None
    try:
        yield
    finally:
        _active = outer


def policy_for(deny: Sequence[Any], deny_files: Sequence[Any] = (), allow: Sequence[Any] = ()) -> Policy:
    """A :class:`Policy` from paths (``str`` or ``Path``); missing paths are fine (they may appear later)."""
    return Policy(tuple(str(p) for p in deny), tuple(str(p) for p in deny_files), tuple(str(p) for p in allow))


__all__ = ["IntegrityError", "Policy", "enforcing", "harness_code", "install", "plugin_code", "policy_for"]
