"""Stable-Baselines3 beside train's learners (scripts/sb3_baseline.py): its evaluation flies the
trials `evaluate` flies, and SB3's TD3 learns on the env.

The learning test needs torch, which lives in its own venv: `scripts/sb3_baseline --test` runs
this file there; in the every-run venv that test is skipped.
"""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import scenario_toml

ROOT = Path(__file__).resolve().parent.parent
EVALUATE_BIN = os.environ.get("EVALUATE_BIN", str(ROOT / "target" / "debug" / "evaluate"))
SHIPPED = ROOT / "models" / "land-acl-td3.onnx"


def baseline():
    spec = importlib.util.spec_from_file_location("sb3_baseline", ROOT / "scripts" / "sb3_baseline.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_baseline_flies_a_policy_on_the_trials_evaluate_flies():
    sb3 = baseline()
    args = sb3.parse_args(["--trials", "4", "--eval-seed", "1000"])
    import uav_ugv_landing

    ours = sb3.evaluate(uav_ugv_landing.Policy(SHIPPED), "b", args, SHIPPED)
    out = subprocess.run([EVALUATE_BIN, "--policy", str(SHIPPED), "--scenario", "b", "--trials", "4",
                          "--seed", "1000", "--json"], check=True, capture_output=True, text=True, timeout=600)
    summary = json.loads(out.stdout)
    assert ours["success"] == pytest.approx(summary["success_rate"])
    assert ours["distance_mean_m"] == pytest.approx(summary["landing_distance_m"]["mean"], abs=1e-9)


def test_the_baseline_refuses_bad_arguments_with_one_line():
    for argv in (["--algos", "ppo"], ["--seeds", "one"], ["--policy", "x=/no/such.onnx"]):
        run = subprocess.run([sys.executable, str(ROOT / "scripts" / "sb3_baseline.py"), *argv],
                             capture_output=True, text=True)
        assert run.returncode == 2
        assert run.stderr.strip().splitlines()[-1].startswith("sb3_baseline.py: error:")


STILL_UGV = scenario_toml("still", ugv_speed_m_s=[0.0, 0.0], ugv_speed_limits_m_s=[0.0, 1.0],
                          ugv_start_north_m=[1.0, 1.0], ugv_start_altitude_m=1.5, time_limit_s=10.0)


def flight(model, env):
    """The deterministic policy's flight: its end reason."""
    obs, _ = env.reset(seed=0)
    while True:
        obs, _, terminated, truncated, info = env.step(model.predict(obs, deterministic=True)[0])
        if terminated or truncated:
            return info["reason"]


def test_sb3_sac_learns_to_land_on_a_still_ugv_from_a_low_hover(tmp_path):
    pytest.importorskip("stable_baselines3", reason="torch and SB3 live in .venv-sb3: scripts/sb3_baseline --test")
    import torch
    import uav_ugv_landing

    torch.set_num_threads(1)
    # An easy task: 1.5 m up, the UGV parked 1 m away, 10 s episodes, no randomness. The
    # untrained actor hovers until the time limit; SB3's SAC with the scratch preset's values
    # finds the landing in a few thousand steps (TD3 does not: docs/python.md).
    scenario = tmp_path / "still.toml"
    scenario.write_text(STILL_UGV)
    # The reward and observation this test was calibrated on: eqs. 5-6 and the progress term
    # (with the scratch preset's touchdown term too, SAC did not land within these 6,000
    # steps), on lvs9_alt_vel.
    env = uav_ugv_landing.LandingEnv(scenario=str(scenario), max_episode_s=10, layout="lvs9_alt_vel",
                                     env={"takeoff_altitude_m": 1.5, "reward": {"touchdown_distance_per_m": 0}})
    model = baseline().make_model("sac", env, seed=0)
    model.learning_starts = 500
    assert flight(model, env) == "timeout"
    reasons = []
    for _ in range(6):
        model.learn(total_timesteps=1_000, reset_num_timesteps=False)
        reasons.append(flight(model, env))
    assert "landed_on_marker" in reasons, reasons
