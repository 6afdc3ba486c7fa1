"""The lean stepping path of fsbench.rollouts gives Gymnasium's env.step bits, step for step, on all three envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import fsbench  # noqa: F401 - registers the fsbench/ envs
from fsbench.envs import make_env
from fsbench.policy import PolicyNetwork
from fsbench.rollouts import LeanEnv, lean_env, rollout
from fsbench.variants import get_variant

FIELDS = ("obs", "actions", "rewards", "terminated", "truncated", "reset_seeds")
VARIANTS = {"Hopper": "jointdec-50-thighjoint", "HalfCheetah": "massinc-200-bthigh", "Walker2d": "lengthinc-100-torsogeom"}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One torch thread (the policy runs on batches of 3): several would spin-wait on shared cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def policy(env: gym.Env) -> PolicyNetwork:
    torch.manual_seed(0)  # an untrained network: Hopper falls within tens of steps (many resets)
    return PolicyNetwork(env.observation_space.shape[0], env.action_space.shape[0])  # type: ignore[index]


@pytest.mark.parametrize("env_name", ["Hopper", "HalfCheetah", "Walker2d"])
def test_lean_rollout_equals_gymnasium(env_name):
    variant = get_variant(env_name, VARIANTS[env_name])

    def make() -> gym.Env:  # a short time limit, so truncation and its reset are exercised too
        return gym.make(variant.gym_id, max_episode_steps=40)

    probe = make()
    assert isinstance(lean_env(probe), LeanEnv)
    act = policy(probe).act
    probe.close()
    ref, ref_stats = rollout(make, act, 3, 130, "lean-test", lean=False)
    got, stats = rollout(make, act, 3, 130, "lean-test")
    for f in FIELDS:
        assert np.array_equal(getattr(got, f), getattr(ref, f)), f
    assert np.array_equal(stats.returns, ref_stats.returns) and np.array_equal(stats.distances, ref_stats.distances)
    assert (ref.reset_seeds[:, 1:] >= 0).any()  # episodes ended inside the blocks (a fall or the time limit)
    if env_name == "HalfCheetah":
        assert ref.truncated.any()  # it never falls: the time limit ended its episodes


def test_step_for_step_with_random_actions():
    """Each lean step's (obs, reward, terminated, truncated) is env.step's, on twin envs."""
    for env_name in ("Hopper", "HalfCheetah", "Walker2d"):
        ref, twin = make_env(env_name), make_env(env_name)
        lean = lean_env(twin)
        assert lean is not None
        g = np.random.default_rng(1)
        o1, _ = ref.reset(seed=3)
        o2, _ = lean.reset(seed=3)
        assert np.array_equal(o1, o2)
        for _ in range(60):
            a = g.uniform(-1, 1, ref.action_space.shape).astype(np.float32)  # type: ignore[arg-type]
            r1, r2 = ref.step(a), lean.step(a)
            assert np.array_equal(r1[0], r2[0]) and r1[1] == r2[1] and r1[2:4] == r2[2:4], env_name
            if r1[2] or r1[3]:
                o1, _ = ref.reset(seed=4)
                o2, _ = lean.reset(seed=4)
        ref.close()
        twin.close()


def test_other_envs_keep_gymnasium_step():
    wrapped = gym.wrappers.TransformReward(make_env("Hopper"), lambda r: 2 * r)
    assert lean_env(wrapped) is None  # a wrapper that changes rewards: env.step is used
    assert lean_env(gym.make("fsbench/Hopper-base-v0", render_mode="rgb_array")) is None
