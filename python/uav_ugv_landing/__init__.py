"""Vision-based UAV landing on a moving UGV, as Gymnasium environments.

The simulator, the rendered downward camera, the Landing Vision System and the observation are
the Rust ones the trainer and the companion use (`train::env::LandingEnv`), so a policy trained
here sees what it will see in flight.

    import gymnasium as gym
    import uav_ugv_landing  # registers UavUgvLanding-v0

    env = gym.make("UavUgvLanding-v0", scenario="b")
    obs, info = env.reset(seed=0)
"""

import gymnasium

from .env import LandingEnv, LandingVectorEnv, Policy

__all__ = ["LandingEnv", "LandingVectorEnv", "Policy"]

gymnasium.register(
    id="UavUgvLanding-v0",
    entry_point="uav_ugv_landing.env:LandingEnv",
    vector_entry_point="uav_ugv_landing.env:LandingVectorEnv",
)
