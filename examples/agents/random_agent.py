"""The smallest agent for tdmpc-bench (docs/agents.md): uniform random actions, learning
nothing. A baseline of its own, and what measures the bridge's cost per step
(results/agents-overhead/README.md).

    PYTHONPATH=examples/agents target/release/tdmpc-bench train \
        --algo py:random_agent:Random --task gym:Pendulum-v1 --env-steps 20000 --out runs/random
"""

import json
import os

import numpy as np


class Random:
    """Uniform actions in a Box action space (numpy's generator directly: Gymnasium's
    Box.sample costs about 13 us, several times the bridge's share of a step)."""

    def __init__(self, observation_space, action_space, *, seed, config):
        self.low, self.high = action_space.low, action_space.high
        self.rng = np.random.default_rng(seed)

    def act(self, observation, *, explore):
        return self.rng.uniform(self.low, self.high).astype(np.float32)

    def observe(self, observation, action, reward, next_observation, terminated, truncated):
        return None

    def save(self, directory):
        with open(os.path.join(directory, "random.json"), "w") as f:
            json.dump(self.rng.bit_generator.state, f)

    def load(self, directory):
        with open(os.path.join(directory, "random.json")) as f:
            self.rng.bit_generator.state = json.load(f)
