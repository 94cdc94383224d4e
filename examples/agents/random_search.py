"""A worked example of your own agent for tdmpc-bench (docs/agents.md): a linear policy
improved by random search, a (1+1) evolution strategy.

Each training episode acts with a perturbed copy of the best weights found so far; an
episode whose return beats the best one's keeps its weights. Evaluation (explore=False)
acts with the best weights. Everything it needs to resume - weights, best return, the
perturbation's random stream - is saved, so a killed run resumes to exactly the rows of an
uninterrupted one.

    PYTHONPATH=examples/agents target/release/tdmpc-bench train \
        --algo py:random_search:RandomSearch --task gym:Pendulum-v1 --env-steps 20000 --out runs/rs

`--set sigma=0.3` (the perturbation's scale) reaches `config` as a TOML value.
"""

import json
import os

import numpy as np


class RandomSearch:
    def __init__(self, observation_space, action_space, *, seed, config):
        self.low, self.high = action_space.low, action_space.high
        self.sigma = float(config.get("sigma", 0.5))
        shape = (int(np.prod(action_space.shape)), int(np.prod(observation_space.shape)) + 1)  # + a bias
        self.best = np.zeros(shape)
        self.best_return = -np.inf
        self.rng = np.random.default_rng(seed)
        self.candidate = self._perturbed()
        self.episode_return = 0.0

    def _perturbed(self):
        return self.best + self.sigma * self.rng.standard_normal(self.best.shape)

    def _policy(self, weights, observation):
        features = np.append(np.asarray(observation, np.float64).reshape(-1), 1.0)
        action = np.tanh(weights @ features).reshape(self.low.shape)
        # tanh gives [-1, 1]; the suite's Box actions are [-1, 1] already, any other bounds rescaled.
        return (self.low + (action + 1.0) * 0.5 * (self.high - self.low)).astype(np.float32)

    def act(self, observation, *, explore):
        return self._policy(self.candidate if explore else self.best, observation)

    def observe(self, observation, action, reward, next_observation, terminated, truncated):
        self.episode_return += reward
        if not (terminated or truncated):
            return None
        improved = self.episode_return > self.best_return
        if improved:
            self.best, self.best_return = self.candidate, self.episode_return
        self.episode_return = 0.0
        self.candidate = self._perturbed()
        return {"best_return": self.best_return, "improved": float(improved)}

    def save(self, directory):
        state = {
            "best": self.best.tolist(),
            "best_return": self.best_return,
            "candidate": self.candidate.tolist(),
            "episode_return": self.episode_return,
            "rng": self.rng.bit_generator.state,
        }
        with open(os.path.join(directory, "random_search.json"), "w") as f:
            json.dump(state, f)

    def load(self, directory):
        with open(os.path.join(directory, "random_search.json")) as f:
            state = json.load(f)
        self.best, self.candidate = np.array(state["best"]), np.array(state["candidate"])
        self.best_return, self.episode_return = state["best_return"], state["episode_return"]
        self.rng.bit_generator.state = state["rng"]
