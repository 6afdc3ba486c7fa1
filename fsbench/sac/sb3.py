"""Conversions between one batched agent and a real Stable-Baselines3 ``SAC`` object.

An agent starts from the weights and RNG states ``SAC("MlpPolicy", env, seed=seed)`` itself produces
(:func:`initial_agent`), and a trained agent is written back into a real ``SAC`` (weights, Adam moments
and steps, entropy coefficient, timestep counters) that SB3 saves itself (:func:`to_sb3`), so
``SAC.load`` and everything downstream of the SB3 trainer work unchanged.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from fsbench.sac.agents import Hyper


def _linears(seq: nn.Module) -> list[nn.Linear]:
    return [m for m in seq if isinstance(m, nn.Linear)]  # type: ignore[attr-defined]


def _pairs(model: Any) -> dict[str, list[list[tuple[nn.Parameter, ...]]]]:
    """Per group and tensor index, the SB3 parameters stacked into it (a fused head concatenates two)."""
    pol = model.policy
    act = _linears(pol.actor.latent_pi)
    actor: list[list[tuple[nn.Parameter, ...]]] = []
    for lin in act:
        actor += [[(lin.weight,)], [(lin.bias,)]]
    actor += [[(pol.actor.mu.weight, pol.actor.log_std.weight)], [(pol.actor.mu.bias, pol.actor.log_std.bias)]]

    def twin(critic: Any) -> list[list[tuple[nn.Parameter, ...]]]:
        nets = [_linears(q) for q in critic.q_networks]
        out: list[list[tuple[nn.Parameter, ...]]] = []
        for k in range(len(nets[0])):
            out += [[(net[k].weight,) for net in nets], [(net[k].bias,) for net in nets]]
        return out

    return {"actor": actor, "critic": twin(pol.critic), "critic_target": twin(pol.critic_target)}


def _stack(parts: tuple[Tensor, ...], is_weight: bool) -> Tensor:
    """SB3 ``Linear`` tensors -> one row of a stack: weights transposed to ``(in, out)``, biases ``(1, out)``."""
    t = torch.cat([p.detach() for p in parts], dim=0)
    return t.T.contiguous() if is_weight else t.view(1, -1)


def sb3_tensors(model: Any, moments: bool = True) -> dict[str, Tensor]:
    """A real SB3 SAC's state in :meth:`fsbench.sac.agents.BatchedSAC.get_agent`'s layout."""
    optims = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    out: dict[str, Tensor] = {}
    for group, tensors in _pairs(model).items():
        opt = optims.get(group)
        for k, rows in enumerate(tensors):
            is_weight = k % 2 == 0
            out[f"{group}.{k}"] = torch.stack([_stack(r, is_weight) for r in rows]).cpu()
            if opt is not None and moments:
                for key in ("exp_avg", "exp_avg_sq"):
                    st = [tuple(opt.state[p][key] if p in opt.state else torch.zeros_like(p) for p in r) for r in rows]
                    out[f"{group}.{k}.{key}"] = torch.stack([_stack(s, is_weight) for s in st]).cpu()
    out["ent.0"] = model.log_ent_coef.detach().cpu().view(1)
    if moments:  # an optimiser that never stepped has no state: its moments are zero
        st = model.ent_coef_optimizer.state.get(model.log_ent_coef, {})
        for key in ("exp_avg", "exp_avg_sq"):
            out[f"ent.0.{key}"] = st.get(key, torch.zeros(1)).detach().cpu().view(1).clone()
    return out


@torch.no_grad()
def load_sb3(model: Any, tensors: dict[str, Tensor], n_updates: int, num_timesteps: int) -> None:
    """Write :meth:`~fsbench.sac.agents.BatchedSAC.get_agent`'s tensors into a real SB3 SAC (in place)."""
    optims = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    for group, params in _pairs(model).items():
        opt = optims.get(group)
        for k, rows in enumerate(params):
            is_weight = k % 2 == 0
            names = [f"{group}.{k}"] + ([f"{group}.{k}.exp_avg", f"{group}.{k}.exp_avg_sq"] if opt is not None else [])
            for name in names:
                stacked = tensors[name]
                for j, parts in enumerate(rows):
                    row = stacked[j].T if is_weight else stacked[j].view(-1)  # (out, in) or (out,)
                    splits = torch.split(row, [p.shape[0] for p in parts], dim=0)
                    for p, value in zip(parts, splits, strict=True):
                        if name == f"{group}.{k}":
                            p.copy_(value)
                        else:
                            st = opt.state[p]  # type: ignore[union-attr]
                            st.setdefault("step", torch.tensor(float(n_updates)))
                            st[name.rsplit(".", 1)[1]] = value.clone().contiguous()
    model.log_ent_coef.copy_(tensors["ent.0"].view(1))
    st = model.ent_coef_optimizer.state[model.log_ent_coef]
    st.update({"step": torch.tensor(float(n_updates)), "exp_avg": tensors["ent.0.exp_avg"].view(1).clone(),
               "exp_avg_sq": tensors["ent.0.exp_avg_sq"].view(1).clone()})
    model.num_timesteps, model._n_updates = int(num_timesteps), int(n_updates)


def quiet_logger(model: Any) -> Any:
    """Give an SB3 model a logger that writes nothing, and return the model.

    Without one, every ``learn`` call configures SB3's default logger, which creates an empty
    ``SB3-<timestamp>`` directory in the system temp dir even at ``verbose=0``: one per checkpoint
    chunk of a build (a 1e6-step unit would leave 100). The values SB3 records stay readable in
    ``model.logger.name_to_value``; logging draws no random numbers, so training is unchanged.
    """
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def _construct(env: Any, seed: int, hyper: Hyper) -> tuple[Any, Tensor, tuple[Any, ...]]:
    """A real ``SAC("MlpPolicy", env, seed=seed, ...)`` with ``hyper`` on CPU (a 1-row replay buffer), and
    the torch and NumPy global RNG states it leaves behind. SB3 seeds Python's, NumPy's and torch's
    global generators: they are restored afterwards, so building agents never changes what the rest of
    the process draws."""
    from stable_baselines3 import SAC

    saved = random.getstate(), np.random.get_state(), torch.get_rng_state()
    try:
        kw = hyper.to_dict()
        hidden = kw.pop("hidden")
        kw["buffer_size"] = 1
        policy_kwargs = None if tuple(hidden) == (256, 256) else {"net_arch": list(hidden)}
        model = SAC("MlpPolicy", env, seed=seed, device="cpu", verbose=0, policy_kwargs=policy_kwargs, **kw)
        return model, torch.get_rng_state(), np.random.get_state()
    finally:
        random.setstate(saved[0])
        np.random.set_state(saved[1])
        torch.set_rng_state(saved[2])


def initial_agent(env: Any, seed: int, hyper: Hyper) -> tuple[dict[str, Tensor], Tensor, tuple[Any, ...]]:
    """The initial state of ``SAC(seed=seed)`` on ``env``: its tensors, and the torch and NumPy global RNG
    states SB3 would go on to draw its action noise and replay samples from. Like SB3, it seeds
    ``env.action_space`` (the warm-up action stream)."""
    model, torch_state, np_state = _construct(env, seed, hyper)
    return sb3_tensors(model), torch_state, np_state


def to_sb3(env: Any, seed: int, hyper: Hyper, tensors: dict[str, Tensor], n_updates: int, num_timesteps: int) -> Any:
    """A real SB3 ``SAC`` holding a trained agent (weights, Adam state, counters), ready for ``save``."""
    model = _construct(env, seed, hyper)[0]
    load_sb3(model, tensors, n_updates, num_timesteps)
    return model
