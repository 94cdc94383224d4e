"""Your own agent in the suite: `--algo py:<module>:<Class>` (docs/agents.md), driven from Rust
(crates/suite/src/algo/py_agent.rs).

The suite owns the loop, as it does for TD-MPC: the env, episode seeds, evaluation, rows,
manifest and checkpoints are the Rust side's. This module imports the agent's class, builds it
on the task's spaces, and checks what crosses between the two: every action against the action
space, every dict `observe` returns. A mistake of the agent's is one message naming the agent,
the method, the env step and what was expected; an exception raised in the agent's own code
keeps its traceback (it is the user's code).
"""

import hashlib
import importlib
import math
import sys
from importlib.metadata import PackageNotFoundError, version

import gymnasium as gym
import numpy as np

# What an agent must have besides its constructor (docs/agents.md).
REQUIRED = ("act", "observe", "save", "load")
# The packages whose versions every manifest of a py: run records, besides the module's own.
PACKAGES = ("numpy", "torch", "gymnasium", "jax", "stable_baselines3")


class UserError(ValueError):
    """A mistake of the agent's or of its spec, with a message for the user: shown without a
    traceback (see gym::python::to_error)."""


def load_class(module, name):
    """The class `name` of `module`, imported from PYTHONPATH, or why not."""
    try:
        imported = importlib.import_module(module)
    except Exception as e:  # noqa: BLE001 - any failure of the user's module is reported as such
        raise UserError(f"py:{module}:{name}: importing {module!r} failed: {type(e).__name__}: {e} (is its "
                        f"directory on PYTHONPATH? sys.path: {', '.join(p for p in sys.path if p) or '-'})") from None
    cls = getattr(imported, name, None)
    if not isinstance(cls, type):
        found = sorted(n for n, v in vars(imported).items() if isinstance(v, type) and not n.startswith("_"))
        raise UserError(f"py:{module}:{name}: {module} has no class {name!r} (its classes: {', '.join(found) or 'none'})")
    missing = [m for m in REQUIRED if not callable(getattr(cls, m, None))]
    if missing:
        raise UserError(f"py:{module}:{name} has no method {', '.join(missing)}: an agent implements act, observe, "
                        f"save and load (docs/agents.md)")
    return cls


def describe(module, name):
    """The manifest's record of the agent (JSON-able): its class, its module's file and that
    file's hash (a changed agent is another run), and the versions of the packages it may use."""
    load_class(module, name)
    imported = sys.modules[module]
    path = getattr(imported, "__file__", None)
    digest = None
    if path is not None:
        with open(path, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
    packages = {}
    for package in PACKAGES + (module.partition(".")[0],):
        try:
            packages[package] = version(package)
        except PackageNotFoundError:
            pass
    return {"agent": f"py:{module}:{name}", "module_file": path, "module_sha256": digest, "packages": packages}


def space(description):
    """A Gymnasium space from the Rust side's description: ("box", shape, low, high, pixels)
    or ("discrete", [n], [], [], False). Image observations are uint8."""
    kind, shape, low, high, pixels = description
    if kind == "discrete":
        return gym.spaces.Discrete(int(shape[0]))
    if pixels:
        return gym.spaces.Box(0, 255, tuple(shape), np.uint8)
    low = np.asarray(low, np.float32).reshape(shape)
    high = np.asarray(high, np.float32).reshape(shape)
    return gym.spaces.Box(low, high, tuple(shape), np.float32)


class Agent:
    """The user's agent as the Rust side holds it: flat values in, checked values out."""

    def __init__(self, module, name, observation, action, seed, config):
        self.name = f"py:{module}:{name}"
        self.observation_space, self.action_space = space(observation), space(action)
        cls = load_class(module, name)
        self.agent = cls(self.observation_space, self.action_space, seed=seed, config=dict(config))

    def _observation(self, values):
        return np.asarray(values, dtype=self.observation_space.dtype).reshape(self.observation_space.shape)

    def act(self, observation, explore, when):
        """The agent's action as flat floats (a Discrete index as one float), checked; `when`
        says where in the run, for messages ("env step 1200")."""
        action = self.agent.act(self._observation(observation), explore=explore)
        return self._checked(action, when)

    def _checked(self, action, when):
        space = self.action_space
        wrong = lambda why: UserError(  # noqa: E731
            f"{self.name}.act returned {_shown(action)} at {when}: {why}; expected an element of {space}")
        if isinstance(space, gym.spaces.Discrete):
            index = action.item() if isinstance(action, np.ndarray) and action.shape == () else action
            if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
                raise wrong("not an int")
            action = index
            if not 0 <= int(action) < space.n:
                raise wrong(f"outside 0..{space.n - 1}")
            return [float(int(action))]
        if not isinstance(action, np.ndarray):
            raise wrong(f"a {type(action).__name__}, not a numpy array")
        if action.shape != space.shape:
            raise wrong(f"shape {action.shape}, not {space.shape}")
        if not np.issubdtype(action.dtype, np.floating):
            raise wrong(f"dtype {action.dtype}, not a float dtype")
        if not np.all(np.isfinite(action)):
            raise wrong("not finite")
        if np.any(action < space.low) or np.any(action > space.high):
            raise wrong("out of bounds")
        return [float(x) for x in action.reshape(-1)]

    def observe(self, observation, action, reward, next_observation, terminated, truncated, when):
        """The agent learns from one transition; its dict of floats (or None), checked."""
        if isinstance(self.action_space, gym.spaces.Discrete):
            action = int(action[0])
        else:
            action = np.asarray(action, dtype=np.float32).reshape(self.action_space.shape)
        metrics = self.agent.observe(self._observation(observation), action, float(reward),
                                     self._observation(next_observation), bool(terminated), bool(truncated))
        if metrics is None:
            return {}
        if not isinstance(metrics, dict) or not all(isinstance(k, str) for k in metrics):
            raise UserError(f"{self.name}.observe returned {_shown(metrics)} at {when}: expected None or "
                            f"a dict of str -> float")
        numbers = {}
        for key, value in metrics.items():
            try:
                number = float(value)
            except (TypeError, ValueError):
                raise UserError(f"{self.name}.observe returned {key!r}: {_shown(value)} at {when}: "
                                f"expected a number") from None
            if not math.isfinite(number):
                raise UserError(f"{self.name}.observe returned {key!r}: {number} at {when}: expected a "
                                f"finite number")
            numbers[key] = number
        return numbers

    def save(self, directory):
        self.agent.save(directory)

    def load(self, directory):
        self.agent.load(directory)


def _shown(value):
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
