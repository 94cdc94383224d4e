"""Gradient updates per second of SB3 SAC under each protocol of python/tdmpc_bench/sb3.py (sac.py before it ran any SB3 algorithm),
on DMControl cup-catch dimensions (8-dim observations, 2-dim actions), at 1 and 2 torch
threads: the median over repetitions of `model.train(gradient_steps=50)` on a replay buffer
of random transitions. Run from the repository root with the project venv:

    .venv/bin/python results/sac-cost/measure.py > results/sac-cost/updates.csv
"""

import statistics
import sys
import time

sys.path.insert(0, "python")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402

from tdmpc_bench import sb3 as protocols  # noqa: E402

OBS, ACT, STEPS, REPS = 8, 2, 50, 7


class Box(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (ACT,), np.float32)


def updates_per_second(name, threads):
    torch.set_num_threads(threads)
    _, params = protocols.resolve([("sac_protocol", name)], "cup", 100_000)
    model = SAC("MlpPolicy", Box(), seed=0, device="cpu", **params)
    rng = np.random.default_rng(0)
    for _ in range(5_000):
        obs, nxt = rng.normal(size=(1, OBS)), rng.normal(size=(1, OBS))
        model.replay_buffer.add(obs, nxt, rng.uniform(-1, 1, (1, ACT)), rng.normal(size=1), np.zeros(1), [{}])
    model._logger = __import__("stable_baselines3.common.logger", fromlist=["configure"]).configure(None, [""])
    model.train(gradient_steps=5, batch_size=model.batch_size)  # warm-up
    times = []
    for _ in range(REPS):
        start = time.perf_counter()
        model.train(gradient_steps=STEPS, batch_size=model.batch_size)
        times.append(time.perf_counter() - start)
    return STEPS / statistics.median(times)


print("protocol,threads,batch_size,net_arch,updates_per_s,ms_per_update")
for name in protocols.PROTOCOLS:
    for threads in (1, 2):
        rate = updates_per_second(name, threads)
        _, params = protocols.resolve([("sac_protocol", name)], "cup", 100_000)
        arch = "x".join(map(str, params["policy_kwargs"]["net_arch"]))
        print(f"{name},{threads},{params['batch_size']},{arch},{rate:.1f},{1e3 / rate:.2f}", flush=True)
