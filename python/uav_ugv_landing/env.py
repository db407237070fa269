"""Gymnasium wrappers of the native landing environment (`_native.Env`, `_native.BatchEnv`)."""

from __future__ import annotations

import json
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from . import _native


def _spaces(native):
    """The observation space of the layout (each value's range from the Rust layout: the 3x3
    state in [0, 1], the range, velocity estimates unbounded) and the action space: velocity
    references north, east, down in [-1, 1] (mapped to m/s by the env's action_scale_m_s and action_fine_scale_m_s,
    added north and east to the UGV's tracked velocity with action_base = "ugv_track")."""
    bounds = np.array(native.bounds, dtype=np.float32).reshape(-1, 2)
    observation = spaces.Box(bounds[:, 0], bounds[:, 1], dtype=np.float32)
    action = spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    return observation, action


def _overrides(layout, camera, max_episode_s, env, policy=None):
    """The JSON object of env fields the keyword arguments change: those of the policy's
    contract first (its layout, camera, control rate, action scale), then the others."""
    over = json.loads(_native.Policy(str(policy)).env_json) if policy is not None else {}
    over.update(env or {})
    if layout is not None:
        over["layout"] = layout
    if camera is not None:
        over["camera"] = {**over.get("camera", {}), **camera}
    if max_episode_s is not None:
        over["max_episode_s"] = max_episode_s
    return json.dumps(over)


def _info(outcome, reason, landing_distance_m):
    if outcome is None:
        return {}
    return {"outcome": outcome, "reason": reason, "landing_distance_m": landing_distance_m}


class Policy:
    """An exported policy file, run by the companion's runtime (tract): `policy(obs)` is its
    action in [-1, 1]^3."""

    def __init__(self, path):
        self._policy = _native.Policy(str(path))

    def __call__(self, obs):
        return np.asarray(self._policy.act(np.asarray(obs, dtype=np.float32).tolist()), dtype=np.float32)


class LandingEnv(gymnasium.Env):
    """The landing on the moving UGV from the downward camera.

    Keyword arguments:
        scenario: `a`, `b`, `basic`, `default`, `frontier` (default: the whole task
            distribution) or a scenario TOML file as `sitl --scenario` takes.
        preset: the `train` preset whose environment this is (`scratch`, `paper`, `fast`).
        layout: the observation (`lvs9`, `lvs9_alt_vel`, `lvs9_track`, `lvs9_alt_vel_h3`).
        camera: camera fields to change, e.g. {"width_px": 320, "height_px": 240, "fov_deg": 120}.
        max_episode_s: time limit after the UGV starts (a truncation).
        env: any other field of train's `[env]` section, as a dict.
        policy: an exported policy file (`train`'s policy.onnx): the env its contract asks
            for (layout, camera, control rate, action scale); `Policy(path)` flies it.

    `step` returns the info keys outcome, reason and landing_distance_m at the episode's end;
    `render()` is the camera frame as an RGB array.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, scenario="frontier", preset="scratch", layout=None, camera=None,
                 max_episode_s=None, env=None, policy=None, render_mode=None):
        self._env = _native.Env(scenario, preset, _overrides(layout, camera, max_episode_s, env, policy))
        self.params = json.loads(self._env.params_json)
        self.metadata = {**self.metadata, "render_fps": self.params["control_rate_hz"]}
        self.observation_space, self.action_space = _spaces(self._env)
        self.fields = self._env.fields
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self.render_mode = render_mode

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(0, 2**63))
        if seed is not None:
            episode_seed = seed
        obs = self._env.reset(episode_seed)
        return np.asarray(obs, dtype=np.float32), {"episode_seed": episode_seed}

    def step(self, action):
        values = np.asarray(action, dtype=np.float32).reshape(3)
        obs, reward, terminated, truncated, outcome, reason, distance = self._env.step(values.tolist())
        return (np.asarray(obs, dtype=np.float32), float(reward), terminated, truncated,
                _info(outcome, reason, distance))

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        grey, width, height = self._env.frame()
        frame = np.frombuffer(grey, dtype=np.uint8).reshape(height, width)
        return np.repeat(frame[:, :, None], 3, axis=2)


class LandingVectorEnv(VectorEnv):
    """`num_envs` landing environments stepped as one batch in Rust over `threads` threads,
    the GIL released; Gymnasium's next-step autoreset (the step after an episode's end resets
    that env and returns its first observation, reward 0). `reset(seed=S)` seeds env i with
    S + i, as Gymnasium's vector envs do; later episodes draw their seeds from the vector env's
    generator. Keyword arguments as `LandingEnv`."""

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs, threads=1, scenario="frontier", preset="scratch", layout=None,
                 camera=None, max_episode_s=None, env=None, policy=None, render_mode=None):
        overrides = _overrides(layout, camera, max_episode_s, env, policy)
        self._envs = _native.BatchEnv(num_envs, threads, scenario, preset, overrides)
        self.num_envs = num_envs
        self.render_mode = None  # the frames of a batch are not rendered
        self.single_observation_space, self.single_action_space = _spaces(self._envs)
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._n_obs = self._envs.n_obs
        self._obs = np.zeros((num_envs, self._n_obs), dtype=np.float32)
        self._autoreset = np.zeros(num_envs, dtype=bool)

    def _next_seed(self):
        return int(self.np_random.integers(0, 2**63))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed if isinstance(seed, int) else None)
        if seed is None:
            seeds = [self._next_seed() for _ in range(self.num_envs)]
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
        for i, s in enumerate(seeds):
            self._obs[i] = self._envs.reset(i, s)
        self._autoreset[:] = False
        return self._obs.copy(), {}

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float32).reshape(self.num_envs, 3)
        obs, transitions = self._envs.step(actions.ravel().tolist())
        self._obs[:] = np.frombuffer(obs, dtype="<f4").reshape(self.num_envs, self._n_obs)
        rewards = np.array([t[0] for t in transitions], dtype=np.float64)
        terminated = np.array([t[1] for t in transitions], dtype=bool)
        truncated = np.array([t[2] for t in transitions], dtype=bool)
        infos: dict[str, Any] = {}
        for i, (_, _, _, outcome, reason, distance) in enumerate(transitions):
            if self._autoreset[i]:
                self._obs[i] = self._envs.reset(i, self._next_seed())
                rewards[i], terminated[i], truncated[i] = 0.0, False, False
            elif outcome is not None:
                infos = self._add_info(infos, _info(outcome, reason, distance), i)
        self._autoreset = terminated | truncated
        return self._obs.copy(), rewards, terminated, truncated, infos
