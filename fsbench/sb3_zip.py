"""SB3 SAC zips from outside: read without SB3's loader, rebuilt before they are stored, scanned before they are read.

An SB3 zip holds ``data`` (JSON; what SB3 cannot write as JSON -- the spaces, the policy class, the
learning-rate schedule, the last observation... -- is a base64 cloudpickle blob under
``":serialized:"``, in every zip SB3 writes), ``policy.pth`` and the optimizers' ``*.pth`` (torch state
dicts) and ``pytorch_variables.pth``. ``SAC.load`` unpickles every ``:serialized:`` entry, so loading a
zip from elsewhere runs whatever code it carries. fsbench never does that:

- :func:`read_sb3_zip` reads a zip from outside: member sizes are checked in the zip directory before
  anything is decompressed, every ``.pth`` is read with ``torch.load(weights_only=True)`` (PyTorch's
  restricted unpickler: tensors and plain containers, no code), ``data`` with ``json.loads``, and the
  ``:serialized:`` entries are never decoded. What fsbench needs comes from the weights' shapes and the
  plain-JSON entries; ``policy_kwargs`` must be plain JSON (a pickled one could set an activation
  function or layer fsbench cannot see), anything else pickled is ignored.
- :func:`rebuild_sb3_zip` writes the zip fsbench stores instead of the original: a fresh SB3 SAC of the
  unit's env, built in this process, given the weights, optimizer states and plain hyperparameters of
  the original, saved by SB3. Its pickles are fsbench's own, so ``SAC.load`` works on it and no byte of
  the original ``data`` reaches the store or an export.
- :func:`pickle_problems` tells whether a stored zip's pickles reach beyond what SB3 itself writes, by
  walking their opcodes with :mod:`pickletools` (nothing is executed): every global the pickle would
  import must be in :data:`TRUSTED_GLOBALS`, and a name it computes rather than spells out is refused.
  :meth:`fsbench.store.Store.verified_path` runs it on every read of ``policy_sb3.zip``, so ``fsbench data
  verify`` fails on, and ``export`` refuses, a zip that would run code (e.g. one an older fsbench copied
  from a release verbatim). The ``.pth`` members are not scanned: SB3 >= 2 reads them with
  ``weights_only=True``.
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import pickletools
import struct
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fsbench.errors import DataError

MAX_MEMBER_BYTES = 256 << 20
"""Largest uncompressed zip member read (a 1e6-step SAC's ``policy.pth`` is about 1.4 MB)."""

STATE_DICTS = ("policy", "actor.optimizer", "critic.optimizer", "ent_coef_optimizer")
"""The ``<name>.pth`` state dicts of an SB3 SAC zip fsbench reads (others are ignored)."""

TRUSTED_GLOBALS = frozenset({
    # what SB3 2.x writes for a SAC MlpPolicy on a Box env (checked on fsbench/shipped/mini/*/policy_sb3.zip)
    "stable_baselines3.sac.policies.SACPolicy", "stable_baselines3.sac.policies.MlpPolicy",
    "stable_baselines3.common.buffers.ReplayBuffer",
    "stable_baselines3.common.type_aliases.TrainFreq", "stable_baselines3.common.type_aliases.TrainFrequencyUnit",
    "stable_baselines3.common.utils.FloatSchedule", "stable_baselines3.common.utils.ConstantSchedule",
    "stable_baselines3.common.utils.LinearSchedule",
    "stable_baselines3.common.noise.NormalActionNoise", "stable_baselines3.common.noise.OrnsteinUhlenbeckActionNoise",
    "gymnasium.spaces.box.Box", "collections.deque", "collections.OrderedDict",
    "numpy.dtype", "numpy.ndarray", "numpy._core.numeric._frombuffer", "numpy.core.numeric._frombuffer",
    "numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct",
    "numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar",
    "numpy.random._pickle.__generator_ctor", "numpy.random._pickle.__bit_generator_ctor",
    "numpy.random._pickle.__randomstate_ctor", "numpy.random._pcg64.PCG64", "numpy.random._mt19937.MT19937",
    "numpy.random.bit_generator.SeedSequence", "numpy.random.bit_generator.__pyx_unpickle_SeedSequence",
    "torch.nn.modules.activation.ReLU", "torch.nn.modules.activation.Tanh",
})
"""Globals a stored SB3 zip's pickles may import: classes and array constructors that build data, never
a function that runs code (``os.system``, ``builtins.exec``, cloudpickle's code-object builders...)."""

_STRING_OPS = {"UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8"}
_MARK, _OBJ = object(), object()


@dataclass
class Sb3Zip:
    """What fsbench reads of an SB3 zip: ``data`` as JSON (pickled entries left encoded), state dicts, variables."""

    data: dict[str, Any]
    params: dict[str, Any] = field(default_factory=dict)
    variables: dict[str, Any] = field(default_factory=dict)


def _member(z: zipfile.ZipFile, name: str, path: Path, hint: str = "") -> bytes:
    info = z.getinfo(name)
    if info.file_size > MAX_MEMBER_BYTES:
        raise DataError(f"{path.name}: member {name} declares {info.file_size} bytes uncompressed, more than the "
                        f"{MAX_MEMBER_BYTES} fsbench reads{hint}", path)
    return z.read(info)


def read_sb3_zip(path: Path, data: bytes, hint: str = "") -> Sb3Zip:
    """The weights and plain JSON of the SB3 zip ``data`` (read from ``path``), without unpickling anything.

    Raises :class:`DataError` naming ``path`` (its message ending in ``hint``) for a file that is not
    such a zip, and for a pickled ``policy_kwargs`` (see the module docstring).
    """
    import torch

    try:
        z = zipfile.ZipFile(io.BytesIO(data))
        names = set(z.namelist())
        if "data" not in names or "policy.pth" not in names:
            raise DataError(f"{path.name} is not an SB3 model zip (it needs members data and policy.pth; it holds "
                            f"{', '.join(sorted(names)[:8]) or 'nothing'}){hint}", path)
        parsed = json.loads(_member(z, "data", path, hint))
        if not isinstance(parsed, dict):
            raise DataError(f"{path.name}: its data member is not a JSON object{hint}", path)
        out = Sb3Zip(parsed)
        for name in STATE_DICTS:
            if f"{name}.pth" in names:
                out.params[name] = torch.load(io.BytesIO(_member(z, f"{name}.pth", path, hint)), map_location="cpu",
                                              weights_only=True)
        if "pytorch_variables.pth" in names:
            variables = torch.load(io.BytesIO(_member(z, "pytorch_variables.pth", path, hint)), map_location="cpu",
                                   weights_only=True)
            out.variables = variables if isinstance(variables, dict) else {}
    except DataError:
        raise
    except Exception as exc:  # BadZipFile, JSON errors, torch's refusal of a non-weights pickle...
        raise DataError(f"cannot read {path.name} as an SB3 model zip ({type(exc).__name__}: {exc}){hint}", path) from exc
    if not isinstance(out.params.get("policy"), dict):
        raise DataError(f"{path.name}: policy.pth is not a state dict{hint}", path)
    kwargs = parsed.get("policy_kwargs", {})
    if isinstance(kwargs, dict) and ":serialized:" in kwargs:
        raise DataError(f"{path.name}: its policy_kwargs are a pickled object (custom policy settings such as an "
                        "activation function); fsbench reads only plain-JSON settings and never unpickles a file "
                        f"from elsewhere{hint}", path)
    return out


def _plain_kwargs(data: dict[str, Any]) -> dict[str, Any]:
    """The SAC constructor arguments recorded as plain JSON of the right type (others keep SB3's defaults)."""
    types: dict[str, tuple[type, ...]] = {"gamma": (float, int), "tau": (float, int), "batch_size": (int,),
                                          "learning_starts": (int,), "gradient_steps": (int,),
                                          "target_update_interval": (int,), "learning_rate": (float, int),
                                          "ent_coef": (str, float, int), "target_entropy": (float, int, str)}
    return {k: data[k] for k, t in types.items()
            if k in data and isinstance(data[k], t) and not isinstance(data[k], bool)}


def rebuild_sb3_zip(z: Sb3Zip, env: Any, hidden: tuple[int, ...]) -> bytes:
    """A fresh SB3 SAC zip for ``env`` holding ``z``'s weights (see the module docstring).

    ``hidden`` is the actor's layer sizes (from :func:`fsbench.policy.from_sb3_state_dict`), used when
    the zip records no ``net_arch``. Raises ``ValueError``/``RuntimeError`` when the weights do not fit.
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.save_util import recursive_getattr

    policy_kwargs = dict(z.data.get("policy_kwargs") or {})
    policy_kwargs.pop("device", None)
    arch = policy_kwargs.get("net_arch")
    if isinstance(arch, list) and len(arch) == 1 and isinstance(arch[0], dict):  # SB3 < 1.8 wrote [dict(pi=, qf=)]
        policy_kwargs["net_arch"] = arch[0]
    policy_kwargs.setdefault("net_arch", list(hidden))
    # buffer_size=1: nothing is trained here; the recorded size is restored below for whoever trains it later
    model = SAC("MlpPolicy", env, policy_kwargs=policy_kwargs, buffer_size=1, device="cpu", seed=0, verbose=0,
                **_plain_kwargs(z.data))
    model.policy.load_state_dict(z.params["policy"], strict=True)
    for name in STATE_DICTS[1:]:
        target = getattr(model, name.split(".")[0], None)
        if name in z.params and target is not None:
            recursive_getattr(model, name).load_state_dict(z.params[name])
    import torch

    with torch.no_grad():
        for name in ("log_ent_coef", "ent_coef_tensor"):
            value, mine = z.variables.get(name), getattr(model, name, None)
            if isinstance(value, torch.Tensor) and isinstance(mine, torch.Tensor) and value.shape == mine.shape:
                mine.copy_(value)
    for name in ("buffer_size", "num_timesteps", "_n_updates", "_episode_num"):
        if isinstance(z.data.get(name), int) and not isinstance(z.data[name], bool) and z.data[name] >= 0:
            setattr(model, name, int(z.data[name]))
    buf = io.BytesIO()
    model.save(buf)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ static scan


def pickle_globals(raw: bytes) -> list[str]:
    """Every global the pickle ``raw`` would import, read from its opcodes without executing anything.

    A name the pickle computes (not spelled out by string opcodes, e.g. the result of a call) is
    reported as ``<computed name>``; extension-registry and persistent-id opcodes as themselves; a
    malformed pickle as ``<malformed pickle>``. The stack is followed with :mod:`pickletools`' own
    description of each opcode, tracking only which items are strings.
    """
    stack: list[object] = []
    memo: dict[int, object] = {}
    out: list[str] = []
    try:
        for op, arg, _ in pickletools.genops(raw):
            name = op.name
            if name == "STACK_GLOBAL":
                qual = stack.pop() if stack else _OBJ
                mod = stack.pop() if stack else _OBJ
                out.append(f"{mod}.{qual}" if isinstance(mod, str) and isinstance(qual, str) else "<computed name>")
                stack.append(_OBJ)
                continue
            if name in ("GLOBAL", "INST"):
                mod, _, qual = str(arg).partition(" ")
                out.append(f"{mod}.{qual}")
            elif name in ("EXT1", "EXT2", "EXT4", "PERSID", "BINPERSID"):
                out.append(f"<{name} opcode>")
            if name in ("PUT", "BINPUT", "LONG_BINPUT"):
                memo[arg if isinstance(arg, int) else -1] = stack[-1] if stack else _OBJ
                continue
            if name == "MEMOIZE":
                memo[len(memo)] = stack[-1] if stack else _OBJ
                continue
            if name in ("GET", "BINGET", "LONG_BINGET"):
                stack.append(memo.get(arg if isinstance(arg, int) else -1, _OBJ))
                continue
            if name in _STRING_OPS:
                stack.append(arg if isinstance(arg, str) else _OBJ)
                continue
            before = op.stack_before
            if pickletools.markobject in before:
                while stack and stack.pop() is not _MARK:
                    pass
                n = before.index(pickletools.markobject)
            else:
                n = len(before)
            del stack[len(stack) - min(n, len(stack)):]
            stack.extend(_MARK if item is pickletools.markobject else _OBJ for item in op.stack_after)
    except (ValueError, IndexError, KeyError, TypeError, struct.error):  # genops on truncated or invalid opcodes
        out.append("<malformed pickle>")
    return out


def pickle_problems(zip_bytes: bytes) -> list[str]:
    """Why the SB3 zip ``zip_bytes`` could run code when SB3 loads it (empty: it could not).

    Each ``:serialized:`` entry of ``data`` is base64-decoded and scanned (:func:`pickle_globals`); any
    global outside :data:`TRUSTED_GLOBALS` is a problem, named with its entry.
    """
    try:
        z = zipfile.ZipFile(io.BytesIO(zip_bytes))
        info = z.getinfo("data")
        if info.file_size > MAX_MEMBER_BYTES:
            return [f"its data member declares {info.file_size} bytes"]
        data = json.loads(z.read(info))
    except (zipfile.BadZipFile, KeyError, ValueError, OSError, EOFError) as exc:
        return [f"not a readable SB3 zip ({type(exc).__name__}: {exc})"]
    if not isinstance(data, dict):
        return ["its data member is not a JSON object"]
    problems: list[str] = []
    for key, value in data.items():
        if not (isinstance(value, dict) and ":serialized:" in value):
            continue
        try:
            raw = base64.b64decode(str(value[":serialized:"]).encode(), validate=True)
        except (binascii.Error, ValueError):
            problems.append(f"data[{key!r}] is not base64")
            continue
        untrusted = sorted({g for g in pickle_globals(raw) if g not in TRUSTED_GLOBALS})
        if untrusted:
            problems.append(f"data[{key!r}] would import {', '.join(untrusted)}")
    return problems
