"""fsbench.sac: the batched SAC is SB3's SAC (same update, same loop), writes SB3's artifacts, resumes bit for bit."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fsbench.envs import make_env
from fsbench.errors import FsbenchError
from fsbench.sac import BatchedSAC, BatchedTrainer, Hyper
from fsbench.sac import sb3 as conv
from fsbench.sac.agents import Batch


def _max_diff(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    assert set(a) == set(b)
    return max((a[k] - b[k]).abs().max().item() for k in a)


def test_update_equals_sb3_train_on_the_same_samples_and_noise(monkeypatch: pytest.MonkeyPatch) -> None:
    """50 gradient steps of real SB3 ``SAC.train`` and of agent 0 of a batch of 2, fed the same replay
    samples and Gaussian noise (SB3's buffer ``sample`` and ``Normal.rsample`` are instrumented to return
    them): every parameter, Adam moment and the entropy coefficient agree to 1e-5."""
    import torch.distributions as dist
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    torch.manual_seed(0)
    hyper = Hyper()
    model = conv._construct(make_env("Hopper"), 0, hyper)[0]
    conv.quiet_logger(model)
    agents = BatchedSAC(2, 11, 3, hyper)
    agents.set_agent(0, conv.sb3_tensors(model))
    agents.set_agent(1, conv.initial_agent(make_env("Hopper"), 1, hyper)[0])
    assert _max_diff(agents.get_agent(0), conv.sb3_tensors(model)) == 0.0

    g = torch.Generator().manual_seed(123)
    n, b = 2, hyper.batch_size
    queue: list[torch.Tensor] = []
    current: dict[str, Batch] = {}

    def sample(batch_size: int, env: object = None) -> ReplayBufferSamples:
        x = current["batch"]
        return ReplayBufferSamples(x.observations[0], x.actions[0], x.next_observations[0], x.dones[0], x.rewards[0])

    monkeypatch.setattr(model.replay_buffer, "sample", sample)
    monkeypatch.setattr(dist.Normal, "rsample", lambda self, sample_shape=(): self.loc + queue.pop(0) * self.scale)
    for _ in range(50):
        batch = Batch(torch.randn(n, b, 11, generator=g), torch.rand(n, b, 3, generator=g) * 2 - 1,
                      torch.randn(n, b, 11, generator=g), (torch.rand(n, b, 1, generator=g) < 0.05).float(),
                      torch.randn(n, b, 1, generator=g))
        noise, next_noise = torch.randn(n, b, 3, generator=g), torch.randn(n, b, 3, generator=g)
        current["batch"], queue[:] = batch, [noise[0], next_noise[0]]
        model.train(gradient_steps=1, batch_size=b)
        assert not queue  # SB3 drew exactly the two samples the batched update uses
        agents.update(batch, noise, next_noise)
    diff = _max_diff(agents.get_agent(0), conv.sb3_tensors(model))
    print(f"max abs difference after 50 gradient steps: {diff:.3g}")
    assert diff < 1e-5
    assert agents.n_updates == model._n_updates == 50


# HalfCheetah never terminates and has other widths (17 -> 6); its dynamics amplify the trainers' float32
# rounding faster: on the AMD EPYC the actions agree to ~1e-6 until step ~170, then drift to ~1e-3 and the
# observations to ~0.1 by step 200 (each reset brings them back to ~1e-9), the weights to ~1e-2. A real
# difference (an order of operations, a width, a reset) shows at the first learning step, at O(1).
_REPLAY_TOLERANCES = {"Hopper": (200, 1e-3, 1e-3), "HalfCheetah": (150, 1e-3, 5e-2)}


@pytest.mark.parametrize("env_name", sorted(_REPLAY_TOLERANCES))
def test_learn_replays_sb3_learn_with_timeouts(env_name: str) -> None:
    """A short real run: the batched trainer with seeds (0, 1) collects what ``SAC(seed).learn`` collects
    (same observations, dones and time-limit truncations, stored as timeouts) and ends at SB3's weights."""
    from stable_baselines3 import SAC

    steps, hyper = 200, Hyper(batch_size=32, buffer_size=200)
    close_steps, obs_atol, weight_atol = _REPLAY_TOLERANCES[env_name]

    def make() -> object:
        return make_env(env_name, max_episode_steps=25)  # short episodes: truncations within the run

    trainer = BatchedTrainer([make, make], [0, 1], hyper)
    trainer.learn(steps)
    for i, seed in enumerate((0, 1)):
        model = conv.quiet_logger(SAC("MlpPolicy", make(), seed=seed, device="cpu", batch_size=32, buffer_size=steps))
        model.learn(steps)
        rb, mine = model.replay_buffer, {k: v[i].numpy() for k, v in trainer.buffers.data.items()}
        assert rb.timeouts.sum() > 0
        if env_name == "Hopper":
            assert rb.dones.sum() > rb.timeouts.sum()  # both kinds of episode end happen
        np.testing.assert_array_equal(mine["timeouts"][:, 0], rb.timeouts[:, 0])
        np.testing.assert_array_equal(mine["dones"][:, 0], rb.dones[:, 0])
        # float32 rounding of the two trainers' forward passes (baddbmm vs SB3's addmm) differs by CPU and
        # grows along the rollout: on Hopper at most 1.3e-4 by step 200 on an AMD EPYC (AVX2), far less elsewhere
        np.testing.assert_allclose(mine["observations"][:close_steps], rb.observations[:close_steps, 0], atol=obs_atol)
        np.testing.assert_allclose(mine["next_observations"][:close_steps], rb.next_observations[:close_steps, 0],
                                   atol=obs_atol)
        assert trainer.episodes[i] == model._episode_num
        # the same samples up to that rounding: 100 updates later Hopper's weights agree to 3.4e-4 on the AMD
        # EPYC (the strict step-for-step check on identical samples is the 1e-5 test above)
        assert _max_diff(trainer.agents.get_agent(i), conv.sb3_tensors(model)) < weight_atol
    # the minibatch masks timeouts out of the terminal flag, as SB3's buffer does
    rows = np.nonzero(trainer.buffers.data["timeouts"][0, :, 0].numpy())[0]
    batch = trainer.buffers.gather(np.stack([rows, rows]))  # agent 0's truncated transitions
    assert trainer.buffers.data["dones"][0, rows].sum() == len(rows) and batch.dones[0].sum() == 0


def test_sb3_zip_written_by_sb3_loads_and_acts_like_the_safetensors_actor(tmp_path: Path) -> None:
    from stable_baselines3 import SAC

    from fsbench.policy import from_sb3_actor, load_weights, save_weights

    hyper = Hyper(batch_size=32, buffer_size=150)
    trainer = BatchedTrainer([lambda: make_env("Hopper")] * 2, [3, 4], hyper)
    trainer.learn(150)
    agent = trainer.agents.get_agent(1)
    model = conv.to_sb3(make_env("Hopper"), 4, hyper, agent, trainer.agents.n_updates, trainer.num_timesteps)
    assert _max_diff(conv.sb3_tensors(model), agent) == 0.0  # weights, Adam moments, entropy coefficient
    model.save(tmp_path / "policy_sb3.zip")
    loaded = SAC.load(tmp_path / "policy_sb3.zip", device="cpu")
    save_weights(from_sb3_actor(model.policy.actor), tmp_path / "policy.safetensors")
    net = load_weights(tmp_path / "policy.safetensors")
    obs = np.random.default_rng(0).normal(size=(64, 11))
    sb3_actions = loaded.predict(obs, deterministic=True)[0]
    np.testing.assert_allclose(sb3_actions, net.act(obs), atol=1e-6)
    np.testing.assert_allclose(sb3_actions, trainer.policy_act(1)(obs), atol=1e-6)
    assert loaded.num_timesteps == 150 and loaded.actor.optimizer.state_dict()["state"][0]["step"] == 50


def test_bad_configuration_is_a_clear_error() -> None:
    from fsbench.suite import SACConfig

    with pytest.raises(FsbenchError, match="does not support use_sde"):
        Hyper.from_sb3_kwargs({"use_sde": True})
    with pytest.raises(FsbenchError, match="trainer = 'fast' is not a SAC trainer"):
        SACConfig(total_timesteps=10, checkpoint_every=5, trainer="fast")


_WORKER = """
import dataclasses, sys
from fsbench import builder
from fsbench.suite import get_suite
tiny = get_suite("tiny")
suite = dataclasses.replace(tiny, sac=dataclasses.replace(tiny.sac, total_timesteps=360, checkpoint_every=120,
                                                          trainer="batched"))
builder.get_suite = lambda name, root=None: suite
builder.train_batched("tiny", ["Hopper/base", "Hopper/massinc-200-torsogeom"], sys.argv[1])
"""


def _train(root: Path, kill_after_checkpoint: bool = False) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", _WORKER, str(root)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)


def test_kill_9_during_a_batched_build_then_resume_gives_the_uninterrupted_weights(tmp_path: Path) -> None:
    """SIGKILL a real batched training process after its first checkpoint; rerunning it finishes with the
    same agent files, byte for byte, as a run never interrupted (the checkpoint holds everything)."""
    from fsbench.builder import BATCHED_FINAL

    def final(root: Path) -> dict[str, bytes]:
        return {u: (root / u / "_work" / BATCHED_FINAL / "agent.safetensors").read_bytes()
                for u in ("Hopper/base", "Hopper/massinc-200-torsogeom")}

    straight = _train(tmp_path / "straight")
    killed_root = tmp_path / "killed"
    proc = _train(killed_root)
    ptr = killed_root / "Hopper/base/_work/checkpoint.json"
    deadline = time.time() + 120
    while not ptr.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, proc.stderr.read().decode()  # type: ignore[union-attr]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    steps = json.loads(ptr.read_text())["steps"]
    assert 0 < steps < 360
    resumed = _train(killed_root)
    assert resumed.wait(timeout=180) == 0, resumed.stderr.read().decode()  # type: ignore[union-attr]
    assert straight.wait(timeout=180) == 0, straight.stderr.read().decode()  # type: ignore[union-attr]
    info = json.loads((killed_root / "Hopper/base/_work" / BATCHED_FINAL / "agent.json").read_text())
    assert info["resumed_from"] == [steps] and info["total_timesteps"] == 360
    assert final(killed_root) == final(tmp_path / "straight")
