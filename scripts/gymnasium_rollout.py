#!/usr/bin/env python3
"""Rolls out a VDFP run's deterministic actor in Gymnasium itself.

An independent check of a checkpoint: the actor is read from
`checkpoint/model.safetensors` with numpy (weights `[inputs, outputs]`),
the time feature `t / max_episode_steps` is appended to each observation as
vdfp-gpu does, and the episodes run in Gymnasium's own MuJoCo task. Prints
each episode's return and length and the first observation entry (for
InvertedPendulum, the cart's position) where the episode ended.

    python scripts/gymnasium_rollout.py RUN_DIR [--episodes N]

Needs numpy, safetensors, mujoco==3.17.0 and gymnasium==1.2.2 (with
imageio and packaging, which Gymnasium's MuJoCo module imports).
"""
import argparse
import pathlib
import tomllib

import gymnasium as gym
import numpy as np
from safetensors.numpy import load_file


def actor_layers(params):
    """(weight [inputs, outputs], bias) per layer. A layer's output width is
    its bias length, so 1-D weights (checkpoints written before shapes were
    recorded) reshape the same way."""
    names, i = [], 0
    while f"actor.hidden{i}.weight" in params:
        names.append(f"actor.hidden{i}")
        i += 1
    names.append("actor.out")
    layers = []
    for name in names:
        w, b = params[f"{name}.weight"], params[f"{name}.bias"]
        layers.append((w.reshape(-1, b.size), b))
    return layers


def act(layers, x):
    for w, b in layers[:-1]:
        x = np.maximum(x @ w + b, 0.0)
    w, b = layers[-1]
    return np.tanh(x @ w + b)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=pathlib.Path)
    ap.add_argument("--episodes", type=int, default=5)
    args = ap.parse_args()
    config = tomllib.loads((args.run / "config.toml").read_text())
    if config["algo"] != "vdfp":
        raise SystemExit(f"{args.run}: algo is {config['algo']!r}; this script reads VDFP's actor")
    params = load_file(args.run / "checkpoint" / "model.safetensors")
    layers = actor_layers(params)
    env = gym.make(config["env"]["task"])
    max_steps = env.spec.max_episode_steps
    low, high = env.action_space.low, env.action_space.high
    for episode in range(args.episodes):
        obs, _ = env.reset(seed=episode)
        total, t = 0.0, 0
        while True:
            x = np.append(obs, t / max_steps).astype(np.float32)
            # vdfp-gpu's agents act in [-1, 1]; the loop maps that onto the control range.
            control = low + (np.clip(act(layers, x), -1.0, 1.0) + 1.0) * 0.5 * (high - low)
            obs, reward, terminated, truncated, _ = env.step(control.astype(np.float32))
            total += reward
            t += 1
            if terminated or truncated:
                break
        print(f"episode {episode}: return {total:.1f}, {t} steps, obs[0] at the end {obs[0]:+.3f}")


if __name__ == "__main__":
    main()
