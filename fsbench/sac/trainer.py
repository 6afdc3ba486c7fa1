"""N SB3 SAC agents collecting and learning together: envs, replay buffers, RNG streams, checkpoints.

Each agent replays exactly what ``SAC("MlpPolicy", env, seed=seed).learn(...)`` does with one env: its
initial weights are SB3's for that seed, its action noise comes from a torch generator in the state
SB3 leaves torch's global generator in, its replay indices from a NumPy ``RandomState`` in the state
SB3 leaves NumPy's global one in, and its warm-up actions from ``env.action_space.sample()`` seeded by
SB3. The loop is SB3's ``collect_rollouts`` with ``train_freq=1``: act (uniform random while
``num_timesteps < learning_starts``), step, store (terminal observation as ``next_obs``, ``timeout =
truncated and not terminated`` so a time-limit end is not a terminal state), reset a finished episode
without a seed, and once ``num_timesteps > learning_starts`` one gradient step of every agent.

:meth:`BatchedTrainer.save` writes everything (parameters, Adam moments, buffers, RNG states, MuJoCo
integration states, time-limit counters, the pending observations) as safetensors + JSON, so a resumed
run continues bit for bit where the killed one stopped; nothing is unpickled when it is read back.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fsbench.errors import FsbenchError
from fsbench.sac.agents import SB3_SAC_DEFAULTS, Batch, BatchedSAC, Hyper

STATE_TENSORS, STATE_JSON = "state.safetensors", "state.json"


def retain_freed_memory() -> bool:
    """Keep freed memory in this process's heap (glibc ``mallopt``), so that the update's MB-sized
    temporaries reuse warm pages instead of being mapped afresh, page-faulted in and unmapped at every
    gradient step. Process-wide and harmless beyond that (the heap stays at its high-water mark); the
    arithmetic is unchanged. :class:`BatchedTrainer` calls it; a no-op returning False without glibc.

    Measured (2026-12-20, N = 5 HalfCheetah-sized agents, CPU time of one update, both cores busy
    with other jobs): 54.8 -> 46.1 ms alone, 43.8 ms with :class:`fsbench.sac.agents._Head`
    (``benchmarks/bench_sac.py --update``)."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
        return bool(libc.mallopt(m_mmap_threshold, 256 << 20)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))
    except (OSError, AttributeError):
        return False
_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class ReplayBuffers:
    """One SB3 ``ReplayBuffer`` (``n_envs=1``, timeouts handled) per agent, stacked as ``(N, capacity, ·)``."""

    def __init__(self, n: int, capacity: int, obs_dim: int, act_dim: int, device: torch.device):
        self.n, self.capacity, self.pos, self.full = n, int(capacity), 0, False
        dims = {"observations": obs_dim, "next_observations": obs_dim, "actions": act_dim}
        self.data = {f: torch.zeros(n, self.capacity, dims.get(f, 1), device=device) for f in _FIELDS}
        self._rows = torch.arange(n, device=device).view(n, 1)

    def size(self) -> int:
        return self.capacity if self.full else self.pos

    def add(self, **values: np.ndarray) -> None:
        """Store one transition per agent (arrays ``(N, ·)``)."""
        for f in _FIELDS:
            v = torch.as_tensor(np.asarray(values[f], dtype=np.float32).reshape(self.n, -1))
            self.data[f][:, self.pos] = v.to(self.data[f].device)
        self.pos += 1
        if self.pos == self.capacity:
            self.full, self.pos = True, 0

    def gather(self, indices: np.ndarray) -> Batch:
        """The minibatch at ``indices (N, B)``; ``dones`` are zeroed where the episode only timed out."""
        idx = torch.as_tensor(indices, device=self._rows.device)
        d = {f: t[self._rows, idx] for f, t in self.data.items()}
        return Batch(d["observations"], d["actions"], d["next_observations"], d["dones"] * (1 - d["timeouts"]),
                     d["rewards"])


def _time_limit(env: Any) -> Any:
    """The env's ``gymnasium.wrappers.TimeLimit`` (it holds the episode's step counter)."""
    from gymnasium.wrappers import TimeLimit

    e = env
    while e is not None:
        if isinstance(e, TimeLimit):
            return e
        e = getattr(e, "env", None)
    raise FsbenchError(f"{env} has no TimeLimit wrapper: make envs with fsbench.envs.make_env")


class BatchedTrainer:
    """``len(env_fns)`` SB3 SAC agents (agent ``i``: env ``env_fns[i]()``, SAC seed ``seeds[i]``), trained together.

    Parameters: ``env_fns`` zero-argument env factories (same observation and action sizes), ``seeds``
    SB3 SAC seeds, ``hyper`` SB3 hyperparameters, ``device`` where networks and buffers live.
    """

    def __init__(self, env_fns: Sequence[Callable[[], Any]], seeds: Sequence[int], hyper: Hyper = SB3_SAC_DEFAULTS,
                 device: str | torch.device = "cpu"):
        from fsbench.sac.sb3 import initial_agent

        if len(env_fns) != len(seeds) or not seeds:
            raise FsbenchError(f"BatchedTrainer needs one seed per env, got {len(env_fns)} envs and {len(seeds)} seeds")
        retain_freed_memory()
        self.envs = [f() for f in env_fns]
        self.seeds, self.hyper, self.device = [int(s) for s in seeds], hyper, torch.device(device)
        obs_dim, act_dim = self.envs[0].observation_space.shape[0], self.envs[0].action_space.shape[0]
        for e in self.envs:
            if e.observation_space.shape != (obs_dim,) or e.action_space.shape != (act_dim,):
                raise FsbenchError(f"batched SAC agents need equal observation/action sizes: {e} differs from {self.envs[0]}")
        self.n, self.obs_dim, self.act_dim = len(self.envs), obs_dim, act_dim
        self.agents = BatchedSAC(self.n, obs_dim, act_dim, hyper, self.device)
        self.noise_rngs: list[torch.Generator] = []
        self.replay_rngs: list[np.random.RandomState] = []
        for i, (env, seed) in enumerate(zip(self.envs, self.seeds, strict=True)):
            tensors, torch_state, np_state = initial_agent(env, seed, hyper)
            self.agents.set_agent(i, tensors)
            self.noise_rngs.append(torch.Generator().manual_seed(0))
            self.noise_rngs[-1].set_state(torch_state)
            self.replay_rngs.append(np.random.RandomState())
            self.replay_rngs[-1].set_state(np_state)
        self.buffers = ReplayBuffers(self.n, hyper.buffer_size, obs_dim, act_dim, self.device)
        self.low = np.stack([e.action_space.low for e in self.envs])
        self.high = np.stack([e.action_space.high for e in self.envs])
        # SB3 resets its VecEnv with the SAC seed at the start of learn(); nothing draws before that
        self.last_obs = np.stack([e.reset(seed=s)[0] for e, s in zip(self.envs, self.seeds, strict=True)])
        self.num_timesteps = 0
        self.episodes = np.zeros(self.n, dtype=np.int64)

    # ---------------------------------------------------------------------------------- the SB3 loop

    def _noise(self, rows: int) -> Tensor:
        """One standard-normal ``(rows, A)`` draw from each agent's stream, stacked ``(N, rows, A)``."""
        return torch.stack([torch.randn(rows, self.act_dim, generator=g) for g in self.noise_rngs]).to(self.device)

    def _actions(self) -> tuple[np.ndarray, np.ndarray]:
        """SB3 ``_sample_action``: (action for the env, scaled action for the buffer), ``(N, A)`` each."""
        low, high = self.low, self.high
        if self.num_timesteps < self.hyper.learning_starts:
            unscaled = np.stack([e.action_space.sample() for e in self.envs])
        else:
            obs = torch.as_tensor(self.last_obs).float().view(self.n, 1, self.obs_dim).to(self.device)
            squashed = self.agents.act(obs, self._noise(1)).cpu().numpy().reshape(self.n, self.act_dim)
            unscaled = low + (0.5 * (squashed + 1.0) * (high - low))  # predict(): unscale_action
        scaled = 2.0 * ((unscaled - low) / (high - low)) - 1.0
        return low + (0.5 * (scaled + 1.0) * (high - low)), scaled

    def step(self) -> None:
        """One env step of every agent, then (past ``learning_starts``) one gradient step of every agent."""
        action, buffer_action = self._actions()
        new_obs, next_obs = self.last_obs.copy(), self.last_obs.copy()
        rewards, dones, timeouts = np.zeros(self.n), np.zeros(self.n), np.zeros(self.n)
        for i, env in enumerate(self.envs):
            obs, rewards[i], terminated, truncated, _ = env.step(action[i])
            next_obs[i] = obs
            dones[i], timeouts[i] = terminated or truncated, truncated and not terminated
            if dones[i]:
                obs, _ = env.reset()
                self.episodes[i] += 1
            new_obs[i] = obs
        self.buffers.add(observations=self.last_obs, next_observations=next_obs, actions=buffer_action,
                         rewards=rewards, dones=dones, timeouts=timeouts)
        self.last_obs = new_obs
        self.num_timesteps += 1
        if self.num_timesteps > self.hyper.learning_starts:
            self.train()

    def train(self) -> dict[str, Tensor]:
        """One gradient step of every agent on its own replay sample and noise (SB3's ``train(1)``)."""
        b = self.hyper.batch_size
        upper = self.buffers.size()
        indices = np.empty((self.n, b), dtype=np.int64)
        for i, rs in enumerate(self.replay_rngs):
            indices[i] = rs.randint(0, upper, size=b)
            rs.randint(0, high=1, size=(b,))  # SB3 also draws the env index (always 0 with one env)
        noise = [(torch.randn(b, self.act_dim, generator=g), torch.randn(b, self.act_dim, generator=g))
                 for g in self.noise_rngs]
        pi_noise = torch.stack([n[0] for n in noise]).to(self.device)
        next_noise = torch.stack([n[1] for n in noise]).to(self.device)
        return self.agents.update(self.buffers.gather(indices), pi_noise, next_noise)

    def learn(self, steps: int, callback: Callable[[BatchedTrainer], None] | None = None, every: int = 250) -> None:
        """Take ``steps`` more env steps per agent; ``callback(self)`` runs every ``every`` steps."""
        for _ in range(int(steps)):
            self.step()
            if callback is not None and self.num_timesteps % every == 0:
                callback(self)

    def policy_act(self, i: int) -> Callable[[np.ndarray], np.ndarray]:
        """Agent ``i``'s deterministic policy for NumPy observations ``(k, obs_dim)`` (for evaluation)."""

        def act(obs: np.ndarray) -> np.ndarray:
            x = torch.as_tensor(np.asarray(obs)).float().to(self.device)
            full = torch.zeros(self.n, x.shape[0], self.obs_dim, device=self.device)
            full[i] = x
            a = self.agents.act(full)[i].cpu().numpy()
            return self.low[i] + (0.5 * (a + 1.0) * (self.high[i] - self.low[i]))

        return act

    # ---------------------------------------------------------------------------------- checkpoints

    def save(self, directory: str | Path) -> None:
        """Write the complete training state to ``directory`` (``state.safetensors`` + ``state.json``)."""
        import mujoco
        from safetensors.torch import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        size = self.buffers.size()
        tensors = {f"agents.{k}": v for k, v in self.agents.state_tensors().items()}
        tensors.update({f"buffer.{f}": t[:, :size] for f, t in self.buffers.data.items()})
        tensors["last_obs"] = torch.as_tensor(self.last_obs)
        envs: list[dict[str, Any]] = []
        for i, (env, g, rs) in enumerate(zip(self.envs, self.noise_rngs, self.replay_rngs, strict=True)):
            tensors[f"rng.noise.{i}"] = g.get_state()
            _, keys, pos, has_gauss, cached = rs.get_state()
            tensors[f"rng.replay.{i}"] = torch.as_tensor(keys.astype(np.int64))
            u = env.unwrapped
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            state = np.empty(mujoco.mj_stateSize(u.model, spec))
            mujoco.mj_getState(u.model, u.data, state, spec)
            tensors[f"mujoco.{i}"] = torch.as_tensor(state)
            envs.append({"replay_rng": [int(pos), int(has_gauss), float(cached)],
                         "env_rng": u.np_random.bit_generator.state,
                         "action_rng": env.action_space.np_random.bit_generator.state,
                         "elapsed_steps": int(_time_limit(env)._elapsed_steps)})
        meta = {"format": "fsbench.BatchedSAC/1", "n": self.n, "seeds": self.seeds, "hyper": self.hyper.to_dict(),
                "num_timesteps": self.num_timesteps, "n_updates": self.agents.n_updates, "buffer_pos": self.buffers.pos,
                "buffer_full": self.buffers.full, "episodes": self.episodes.tolist(), "envs": envs}
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, str(d / STATE_TENSORS))
        tmp = d / (STATE_JSON + ".tmp")
        tmp.write_text(json.dumps(meta))
        os.replace(tmp, d / STATE_JSON)

    def load(self, directory: str | Path) -> None:
        """Continue from :meth:`save`'s files (the trainer must have been built with the same envs and seeds)."""
        import mujoco
        from safetensors.torch import load_file

        d = Path(directory)
        try:
            meta = json.loads((d / STATE_JSON).read_text())
            tensors = load_file(str(d / STATE_TENSORS))
        except (OSError, ValueError) as exc:
            raise FsbenchError(f"unreadable batched SAC checkpoint {d}: {exc}; delete it to restart training") from exc
        if meta.get("seeds") != self.seeds or meta.get("hyper") != self.hyper.to_dict():
            raise FsbenchError(f"checkpoint {d} is of other agents (seeds {meta.get('seeds')}); delete it to restart")
        self.agents.load_state_tensors({k[7:]: v.to(self.device) for k, v in tensors.items() if k.startswith("agents.")},
                                       meta["n_updates"])
        size = tensors["buffer.observations"].shape[1]
        for f, t in self.buffers.data.items():
            t[:, :size] = tensors[f"buffer.{f}"].to(t.device)
        self.buffers.pos, self.buffers.full = int(meta["buffer_pos"]), bool(meta["buffer_full"])
        self.last_obs = tensors["last_obs"].numpy().copy()
        self.num_timesteps, self.episodes = int(meta["num_timesteps"]), np.asarray(meta["episodes"], dtype=np.int64)
        for i, (env, info) in enumerate(zip(self.envs, meta["envs"], strict=True)):
            self.noise_rngs[i].set_state(tensors[f"rng.noise.{i}"])
            pos, has_gauss, cached = info["replay_rng"]
            self.replay_rngs[i].set_state(("MT19937", tensors[f"rng.replay.{i}"].numpy().astype(np.uint32), pos,
                                           has_gauss, cached))
            u = env.unwrapped
            mujoco.mj_setState(u.model, u.data, tensors[f"mujoco.{i}"].numpy(), mujoco.mjtState.mjSTATE_INTEGRATION)
            mujoco.mj_forward(u.model, u.data)
            u.np_random.bit_generator.state = info["env_rng"]
            env.action_space.np_random.bit_generator.state = info["action_rng"]
            _time_limit(env)._elapsed_steps = info["elapsed_steps"]
