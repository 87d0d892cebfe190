"""Golden trajectories for the Gymnasium-equality tests (tests/env_gymnasium.rs).

Run once, with the reference packages that are NOT needed at run time:
    python3 -m venv /tmp/gymvenv
    /tmp/gymvenv/bin/pip install gymnasium==1.2.2 mujoco==3.17.0 imageio packaging
    /tmp/gymvenv/bin/python scripts/make_env_fixtures.py tests/fixtures/env

Each fixture holds a start state (taken from a seeded Gymnasium reset), a
fixed action sequence (some actions outside the control range, to exercise
MuJoCo's clamping and the cost on the raw action) and Gymnasium's answer for
every step up to and including the one that ends the episode.
"""

import json
import sys
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

assert gym.__version__ == "1.2.2", gym.__version__
assert mujoco.__version__ == "3.17.0", mujoco.__version__

# (task, name, reset seed, action seed, action scale, steps)
CASES = [
    ("HalfCheetah-v5", "random", 1, 11, 1.0, 60),
    ("HalfCheetah-v5", "out_of_bounds", 2, 12, 1.6, 60),
    ("HalfCheetah-v5", "zero", 3, None, 0.0, 40),
    ("Walker2d-v5", "random", 1, 21, 1.0, 80),
    ("Walker2d-v5", "falls", 2, 22, 1.5, 400),
    ("Walker2d-v5", "gentle", 3, 23, 0.05, 80),
    ("Hopper-v5", "random", 1, 31, 1.0, 80),
    ("Hopper-v5", "gentle", 3, 33, 0.05, 80),
    ("Hopper-v5", "falls", 2, 32, 1.5, 400),
    ("InvertedPendulum-v5", "falls", 1, 41, 3.0, 200),
    ("InvertedPendulum-v5", "gentle", 2, 42, 0.05, 60),
    ("InvertedDoublePendulum-v5", "falls", 1, 51, 1.0, 200),
    ("InvertedDoublePendulum-v5", "gentle", 2, 52, 0.02, 40),
]


def main(out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    for task, name, reset_seed, action_seed, scale, steps in CASES:
        env = gym.make(task).unwrapped
        env.reset(seed=reset_seed)
        qpos = env.data.qpos.copy()
        qvel = env.data.qvel.copy()
        low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
        if action_seed is None:
            actions = np.zeros((steps, env.model.nu))
        else:
            rng = np.random.default_rng(action_seed)
            actions = rng.uniform(low * scale, high * scale, size=(steps, env.model.nu))
        env.set_state(qpos, qvel)
        records = []
        for a in actions:
            obs, reward, terminated, truncated, info = env.step(a.astype(np.float64))
            records.append({
                "obs": [float(x) for x in obs],
                "reward": float(reward),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
                "info": {k: float(v) for k, v in info.items()},
            })
            if terminated or truncated:
                break
        fixture = {
            "task": task,
            "generator": "gymnasium 1.2.2, mujoco 3.17.0 (scripts/make_env_fixtures.py)",
            "qpos": [float(x) for x in qpos],
            "qvel": [float(x) for x in qvel],
            "actions": [[float(x) for x in a] for a in actions[: len(records)]],
            "steps": records,
        }
        path = out_dir / f"{task}__{name}.json"
        path.write_text(json.dumps(fixture) + "\n")
        ended = "terminated" if records[-1]["terminated"] else "ran"
        print(f"{path}: {len(records)} steps, {ended}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/env"))
