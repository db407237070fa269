"""The Python package (`python/`, built by maturin): the Rust landing env as a Gymnasium env.
It passes Gymnasium's checker, gives what the Rust env gives bit for bit for the same seed and
actions (train's `rollout` example is the reference), its vector env gives what N single envs
give, and a policy file from `train` flies through it."""

import json
import os
import subprocess

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import uav_ugv_landing
from conftest import ROOT

ROLLOUT_BIN = os.environ.get("ROLLOUT_BIN", str(ROOT / "target" / "debug" / "examples" / "rollout"))


def actions(seed, n):
    return np.random.default_rng(seed).uniform(-1, 1, size=(n, 3)).astype(np.float32)


def test_the_env_passes_gymnasiums_checker_and_registers_as_uav_ugv_landing_v0():
    env = gym.make("UavUgvLanding-v0", scenario="b", render_mode="rgb_array")
    assert isinstance(env.unwrapped, uav_ugv_landing.LandingEnv)
    check_env(env.unwrapped, skip_render_check=False)
    obs, info = env.reset(seed=7)
    assert obs.shape == (39,) and obs.dtype == np.float32  # scratch: lvs9_alt_vel_h3
    assert env.unwrapped.fields[9] == "range_m"
    frame = env.render()
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8 and frame.std() > 5


def test_an_episode_equals_the_rust_envs_bit_for_bit():
    moves = actions(11, 40)
    rust = subprocess.run([ROLLOUT_BIN, "--scenario", "b", "--seed", "5"], check=True, capture_output=True,
                          text=True, input="".join(json.dumps(a.tolist()) + "\n" for a in moves))
    expected = [json.loads(line) for line in rust.stdout.splitlines()]
    env = uav_ugv_landing.LandingEnv(scenario="b")
    obs, _ = env.reset(seed=5)
    assert obs.tolist() == np.float32(expected[0]["obs"]).tolist()
    for a, want in zip(moves, expected[1:]):
        obs, reward, terminated, truncated, info = env.step(a)
        assert obs.tolist() == np.float32(want["obs"]).tolist()
        assert np.float32(reward) == np.float32(want["reward"])
        assert (terminated or truncated) == want["done"]
        assert info.get("reason") == want["reason"]
    assert len(expected) == 41


def test_the_vector_env_steps_n_envs_as_the_single_envs_do_and_autoresets():
    n, steps = 3, 30
    vector = gym.make_vec("UavUgvLanding-v0", num_envs=n, vectorization_mode="vector_entry_point",
                          threads=2, scenario="a", max_episode_s=1.0)
    assert vector.observation_space.shape == (n, 39)
    obs, _ = vector.reset(seed=20)
    singles = [uav_ugv_landing.LandingEnv(scenario="a", max_episode_s=1.0) for _ in range(n)]
    single_obs = [e.reset(seed=20 + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(obs, np.stack(single_obs))
    moves = actions(3, steps * n).reshape(steps, n, 3)
    ended = np.zeros(n, dtype=bool)
    for k in range(steps):
        obs, rewards, terminated, truncated, infos = vector.step(moves[k])
        for i, e in enumerate(singles):
            if ended[i]:
                continue
            o, r, te, tr, info = e.step(moves[k, i])
            assert np.array_equal(obs[i], o) and rewards[i] == np.float32(r), (k, i)
            assert (terminated[i], truncated[i]) == (te, tr)
            if te or tr:
                assert infos["_reason"][i] and infos["reason"][i] == info["reason"]
                ended[i] = True
    # 1 s of a 10 Hz env: every episode ended (a timeout truncates) and was reset the step after.
    assert ended.all()
    assert not (terminated | truncated).all()


@pytest.mark.parametrize("name, last_field", [
    ("land-acl-td3.onnx", "velocity_down_m_s_prev2"),  # lvs9_alt_vel_h3, learned from scratch
    ("land-acl-td3-pid-demos.onnx", "marker_unseen_s"),  # lvs9_track: the contract's, not the preset's
])
def test_the_shipped_policies_land_through_the_package_on_their_contracts_layout(name, last_field):
    path = ROOT / "models" / name
    policy = uav_ugv_landing.Policy(path)
    env = uav_ugv_landing.LandingEnv(scenario="a", policy=path)
    assert env.fields[-1] == last_field
    obs, _ = env.reset(seed=0)
    for _ in range(400):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            break
    assert info["outcome"] == "success" and info["landing_distance_m"] < 0.8, info


def test_bad_arguments_are_one_clear_error():
    with pytest.raises(ValueError, match="no built-in one"):
        uav_ugv_landing.LandingEnv(scenario="nowhere-such")
    with pytest.raises(ValueError, match="layout"):
        uav_ugv_landing.LandingEnv(layout="lvs10")
    env = uav_ugv_landing.LandingEnv(scenario="a")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="3 finite values"):
        env.step([0.0, float("nan"), 0.0])
    with pytest.raises(ValueError):
        env.step([0.0, 0.0])
