"""The one environment factory that the Rust agent and the SB3 baselines both use.

Every task id names one family:
  gym:<Gymnasium id>          e.g. gym:Pendulum-v1, gym:HalfCheetah-v5, or an env that a package
                              registers through Gymnasium's entry points
  gym:<module>:<Gymnasium id> a user's own env: <module> is imported first (it calls
                              gymnasium.register), as gymnasium.make("module:EnvId") does
  dmc:<domain>-<task>         dm_control suite, e.g. dmc:cartpole-swingup ("cup" = ball_in_cup)
  mw:<task>-v3                Meta-World v3, goal-observable, as the published runs use it (see MetaWorldTask)

Whatever the family, `make` returns a gymnasium.Env with the same conventions:
  - observations are flat, C-contiguous float32 vectors;
  - Box actions are rescaled to [-1, 1];
  - time limits end episodes with truncated=True, true terminal states with terminated=True;
  - reset(seed=s) determines the episode completely (dm_control and Meta-World ignore
    Gymnasium's seed argument on their own; the wrappers here reseed them);
  - info["success"] exists (as a bool) where the task defines success;
  - made with render_size=(width, height), the Bridge renders the current state as a
    height x width x 3 uint8 image (for videos): dm_control's physics.render (camera 2 for
    quadruped, else 0, as the TD-MPC reference's pixels), Meta-World's corner2 camera (upright), and
    Gymnasium's own rgb_array rendering, resized where the env has a fixed size.
  - made with pixels={...} (see `pixels`), observations are images instead: uint8 frames,
    channels first, through the classic pipeline of Gymnasium's wrappers.
Action repeat is not applied here: the Rust side owns it (crates/gym/src/action_repeat.rs).
"""

import ctypes.util
import os
import sys
import traceback

# Headless rendering, chosen before MuJoCo's GL stack is imported: the user's MUJOCO_GL
# (lowercased, as mujoco reads it and dm_control does not), else EGL where its library is
# installed, else OSMesa (software GL, slower, no display either).
HEADLESS_GL = {"egl": "EGL", "osmesa": "OSMesa"}
os.environ["MUJOCO_GL"] = os.environ.get("MUJOCO_GL", "").strip().lower() or next(
    (gl for gl, lib in HEADLESS_GL.items() if ctypes.util.find_library(lib)), "egl")

import gymnasium as gym
import numpy as np

# Gymnasium's env checker warns about Meta-World's and dm_control's loose space bounds on
# every step; errors still surface as exceptions.
gym.logger.min_level = 40

# dm_control domain names that the task ids spell differently (as the TD-MPC reference does).
DMC_DOMAIN_ALIASES = {"cup": "ball_in_cup", "point-mass": "point_mass"}


def _as_obs(x):
    return np.ascontiguousarray(np.asarray(x, dtype=np.float32).reshape(-1))


def _as_pixels(x):
    return np.ascontiguousarray(np.asarray(x, dtype=np.uint8).reshape(-1))


# dm_control's suite tasks end every episode by a time limit at 1000 steps (their 20 or 25 s).
DMC_EPISODE_STEPS = 1000


class DMControl(gym.Env):
    """A dm_control suite task with Gymnasium semantics.

    The state observation is every entry of the task's observation dict, in the dict's own
    (OrderedDict) order, each flattened in C order, concatenated as float32.
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, domain, task, seed=0):
        suite = _dm_control_suite()

        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self._camera = 2 if domain == "quadruped" else 0
        self.render_mode = "rgb_array"
        spec = self._env.action_spec()
        self._act_low = spec.minimum.astype(np.float64)
        self._act_high = spec.maximum.astype(np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=spec.shape, dtype=np.float32)
        obs_dim = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
        self.observation_space = gym.spaces.Box(
            -np.inf, np.inf, shape=(obs_dim,), dtype=np.float32
        )

    @staticmethod
    def _flatten(observation):
        return _as_obs(np.concatenate([np.asarray(v).reshape(-1) for v in observation.values()]))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            # The task draws its initial state from this RandomState.
            self._env.task.random.seed(seed)
        ts = self._env.reset()
        return self._flatten(ts.observation), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        scaled = self._act_low + (action + 1.0) * 0.5 * (self._act_high - self._act_low)
        ts = self._env.step(scaled)
        # dm_control ends every episode with last(); discount 0 marks a true terminal state.
        terminated = bool(ts.last() and ts.discount == 0.0)
        truncated = bool(ts.last() and not terminated)
        return self._flatten(ts.observation), float(ts.reward or 0.0), terminated, truncated, {}

    def render_frame(self, width, height, camera=None):
        return self._env.physics.render(height, width, camera_id=self._camera if camera is None else camera)


# The Meta-World protocol of the published results (TD-MPC2 repository, tdmpc2/envs/metaworld.py
# and trainer/online_trainer.py; its results/ hold TD-MPC2's, TD-MPC's and SAC's curves): the
# goal-observable task, a new object and goal position at every reset, episodes of 100 agent
# steps at action repeat 2 (the Rust side repeats: crates/gym/src/task.rs), so 200 simulator
# steps ending in truncation, and success = info["success"] at the last step
# (crates/suite/src/protocol.rs).
MW_EPISODE_STEPS = 200


class MetaWorldTask(gym.Env):
    """A Meta-World v3 goal-observable task whose reset(seed) draws the episode's object and
    goal positions from the task's continuous distribution with that seed.

    Meta-World's reset ignores its seed argument and, by default, freezes the positions drawn
    at construction: unfreeze them and draw them from the env's own generator, reseeded per
    episode. Like the published wrapper, each reset is followed by one zero-action step whose
    observation is not returned.
    """

    def __init__(self, name, seed):
        from metaworld import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE

        self.env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{name}-goal-observable"](seed=seed)
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        # The camera of the published runs' videos: the TD-MPC2 repository moves corner2 to
        # (0.75, 0.075, 0.7) (envs/metaworld.py, `model.cam_pos[2]`, corner2's index there too).
        import mujoco

        corner2 = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_CAMERA, "corner2")
        self.env.model.cam_pos[corner2] = [0.75, 0.075, 0.7]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, self.env.observation_space.shape, np.float32)
        self.action_space = self.env.action_space
        self.render_mode = "rgb_array"

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self.env.seed(seed)
        obs, info = self.env.reset()
        self.env.step(np.zeros(self.action_space.shape, dtype=np.float32))
        return _as_obs(obs), {}

    def step(self, action):
        obs, reward, _, truncated, info = self.env.step(np.asarray(action, dtype=np.float32))
        # Meta-World never terminates: a reached goal is not a terminal state.
        return _as_obs(obs), float(reward), False, bool(truncated), _success(info)

    def render_frame(self, width, height, camera=None):
        import mujoco

        if getattr(self, "_renderer", None) is None or (self._renderer.width, self._renderer.height) != (width, height):
            self._renderer = mujoco.Renderer(self.env.model, height, width)
        self._renderer.update_scene(self.env.data, camera="corner2" if camera is None else camera)
        # Meta-World's cameras were set for mujoco-py, whose images came out upside down.
        return self._renderer.render()[::-1]


def _success(info):
    return {"success": bool(info["success"] > 0.5)} if "success" in info else {}


def _flattenable(space):
    if isinstance(space, gym.spaces.Box):
        return True
    if isinstance(space, gym.spaces.Dict):
        return all(_flattenable(s) for s in space.spaces.values())
    if isinstance(space, gym.spaces.Tuple):
        return all(_flattenable(s) for s in space.spaces)
    return False


class FlatFloat32(gym.ObservationWrapper):
    """Flatten any Box/Dict/Tuple observation into one float32 vector."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = gym.spaces.flatten_space(env.observation_space)
        self.observation_space.dtype = np.dtype(np.float32)
        self._source = env.observation_space

    def observation(self, observation):
        return _as_obs(gym.spaces.flatten(self._source, observation))


# MUJOCO_GL's values that mujoco and dm_control both take, besides HEADLESS_GL: those that
# mean GLFW (which needs a display) and those that turn rendering off.
GL_GLFW = ("glfw", "1", "true", "on", "enable", "enabled")
GL_OFF = ("0", "false", "off", "disable", "disabled")
GL_CHOICES = "unset it (EGL where libEGL is installed, else OSMesa) or set egl or osmesa (glfw needs a display)"


def _check_gl(rendering):
    """MUJOCO_GL refused, with the choices, where MuJoCo's import would refuse it with a
    traceback, or where `rendering` (with MuJoCo) is needed and it cannot render."""
    gl = os.environ["MUJOCO_GL"]
    if gl not in tuple(HEADLESS_GL) + GL_GLFW + GL_OFF:
        raise UserError(f"MUJOCO_GL={gl!r} is not a rendering backend that MuJoCo and dm_control both take: "
                        f"{GL_CHOICES}")
    if rendering and gl in GL_OFF:
        raise UserError(f"MUJOCO_GL={gl!r} turns rendering off, and this needs rendering: {GL_CHOICES}")
    if rendering and gl in GL_GLFW and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise UserError(f"MUJOCO_GL={gl!r} renders through GLFW, which needs a display, and there is none "
                        f"(DISPLAY is unset): {GL_CHOICES}")


def _gl_hint(error):
    """What to install or set, where `error` was raised inside MuJoCo's rendering stack."""
    modules = (frame.f_globals.get("__name__", "") for frame, _ in traceback.walk_tb(error.__traceback__))
    if not any(m.startswith(("mujoco", "dm_control._render", "OpenGL", "glfw")) for m in modules):
        return ""
    return (f" (MuJoCo renders with MUJOCO_GL={os.environ['MUJOCO_GL']} here; headless rendering needs "
            "MUJOCO_GL=egl with libEGL (apt-get install libegl1 libegl-mesa0) or MUJOCO_GL=osmesa with "
            "libOSMesa (apt-get install libosmesa6))")


def _dm_control_suite():
    _check_gl(rendering=False)
    # torch (with torch._dynamo) must be imported before dm_control brings up MuJoCo's EGL
    # stack, or a later torch import in the same process (SB3) segfaults in triton.
    import torch._dynamo  # noqa: F401
    from dm_control import suite

    return suite


def _dmc_catalogue():
    suite = _dm_control_suite()

    aliases = {v: k for k, v in DMC_DOMAIN_ALIASES.items()}
    return {
        f"dmc:{aliases.get(domain, domain)}-{task.replace('_', '-')}": (domain, task)
        for domain, task in suite.ALL_TASKS
    }


class UserError(ValueError):
    """A task id or environment that cannot be used, with a message for the user: the Rust
    side (gym::python::to_error) shows the message of any exception of this name alone,
    without a traceback."""


def import_env_module(module):
    """Import the module that registers a user's environments, or say why it cannot be."""
    import importlib

    try:
        importlib.import_module(module)
    except Exception as e:  # noqa: BLE001 - any failure of the user's module is reported as such
        raise UserError(
            f"importing {module!r}, which should register the environment, failed: {type(e).__name__}: {e} "
            f"(is its directory on PYTHONPATH?)"
        ) from None


def _registered(name):
    """gym:<module>:<id> -> <id>, with <module> imported; gym:<id> -> <id>."""
    module, _, env_id = name.rpartition(":")
    if module:
        import_env_module(module)
    return env_id


def _mw_catalogue():
    _check_gl(rendering=False)
    import metaworld

    return {f"mw:{name}": name for name in metaworld.ALL_V3_ENVIRONMENTS}


def _gym_catalogue():
    return {
        f"gym:{env_id}": env_id
        for env_id in gym.envs.registry
        if not env_id.startswith("Meta-World/")
    }


CATALOGUES = {"gym": _gym_catalogue, "dmc": _dmc_catalogue, "mw": _mw_catalogue}


def task_ids(family):
    """All task ids of one family (gym, dmc, mw) that this factory can make, sorted."""
    if family not in CATALOGUES:
        raise ValueError(f"unknown task family {family!r}; known: {sorted(CATALOGUES)}")
    return sorted(CATALOGUES[family]())


def make(task_id, seed=0, render_size=None, pixels=None, repeat=1):
    """Make the environment named by task_id (see the module doc), seeded with seed; with
    render_size=(width, height), able to render frames of that size (see the module doc); with
    pixels (a dict of pixel options, see with_pixels), observing images, each step repeating
    its action `repeat` times below the pipeline (so frames are rendered and stacked once per
    agent step, as the TD-MPC reference's wrappers do)."""
    family, _, name = task_id.partition(":")
    _check_gl(rendering=(pixels is not None or render_size is not None) and _renders_with_mujoco(family, name))
    if pixels is not None:
        size = pixel_options(pixels)["size"]
        env = make(task_id, seed, render_size or (size, size))
        return with_pixels(ActionRepeat(env, repeat) if repeat > 1 else env, task_id, pixels)
    catalogue = CATALOGUES.get(family)
    if catalogue is None or not name:
        raise ValueError(f"task id {task_id!r} must look like gym:<id>, dmc:<domain>-<task> or mw:<task>-v3")
    if family == "gym":
        return _gymnasium(_registered(name), task_id, render_size)
    entries = catalogue()
    if task_id not in entries:
        raise KeyError(f"unknown task id {task_id!r}")
    if family == "dmc":
        domain, task = entries[task_id]
        return DMControl(domain, task, seed=seed)
    return gym.wrappers.TimeLimit(MetaWorldTask(entries[task_id], seed), MW_EPISODE_STEPS)


def _renders_with_mujoco(family, name):
    """Whether the task renders through MuJoCo's GL stack: DMControl and Meta-World do, of
    Gymnasium's envs those registered from gymnasium.envs.mujoco (classic control does not)."""
    if family != "gym":
        return True
    try:
        entry_point = gym.spec(_registered(name)).entry_point
    except Exception:  # noqa: BLE001 - an id that is no env is refused by make itself
        return False
    return isinstance(entry_point, str) and entry_point.startswith("gymnasium.envs.mujoco")


def _gymnasium(env_id, task_id, render_size=None):
    """A Gymnasium env with flat float32 observations and actions in [-1, 1]."""
    if env_id not in gym.envs.registry:
        raise KeyError(f"unknown task id {task_id!r}")
    missing = None
    try:
        env = gym.make(env_id) if render_size is None else _rendering(env_id, task_id, render_size)
    except gym.error.DependencyNotInstalled as e:
        missing = str(e)
    if missing is not None:
        # Raised outside the handler: the failed make's frames are not kept as its context.
        raise UserError(f"{task_id} cannot be made here: {missing}")
    if not _flattenable(env.observation_space):
        raise UserError(
            f"{task_id}: its observation space {env.observation_space} is not supported: observations must be a Box "
            f"(or a Dict or Tuple of Boxes, flattened)"
        )
    if not isinstance(env.action_space, (gym.spaces.Box, gym.spaces.Discrete)):
        raise UserError(f"{task_id}: its action space {env.action_space} is not supported: actions must be a Box")
    if not isinstance(env.observation_space, gym.spaces.Box) or env.observation_space.dtype != np.float32 \
            or len(env.observation_space.shape) != 1:
        env = FlatFloat32(env)
    space = env.action_space
    if isinstance(space, gym.spaces.Box):
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise UserError(
                f"{task_id}: its action space {space} is unbounded in some dimension: the agents act in [-1, 1], "
                f"mapped linearly onto the Box's low and high, so every bound must be finite (clip or bound the "
                f"env's actions, e.g. gymnasium.wrappers.ClipAction over a bounded Box)")
        if not (np.all(space.low == -1.0) and np.all(space.high == 1.0)):
            env = gym.wrappers.RescaleAction(env, -1.0, 1.0)
    return env


def _rendering(env_id, task_id, size):
    """gym.make with rgb_array rendering, at `size` where the env takes a size (MuJoCo's do)."""
    try:
        env = gym.make(env_id, render_mode="rgb_array", width=size[0], height=size[1])
    except TypeError:
        try:
            env = gym.make(env_id, render_mode="rgb_array")
        except TypeError as e:
            raise UserError(f"{task_id} cannot render: it takes no render_mode ({e})") from None
    if "rgb_array" not in env.metadata.get("render_modes", []):
        raise UserError(f"{task_id} cannot render: it offers no rgb_array render mode")
    return env


def _resized(frame, width, height, task_id):
    frame = _as_bytes(np.asarray(frame), task_id)
    if frame.ndim == 2:  # grayscale
        frame = np.stack([frame] * 3, axis=-1)
    if frame.ndim != 3 or frame.shape[2] < 3:
        raise UserError(f"{task_id} rendered a frame of shape {frame.shape}, not height x width x RGB")
    if frame.shape[:2] != (height, width):
        from PIL import Image

        frame = np.asarray(Image.fromarray(frame[..., :3]).resize((width, height), Image.BILINEAR))
    return np.ascontiguousarray(frame[..., :3])


def _as_bytes(frame, task_id):
    """A rendered frame as uint8: floats in [0, 1] (as some renderers give them) scaled to
    0..255, integers in 0..255 as they are; anything else is refused, never cast into a black
    or wrapped-around image."""
    if frame.dtype == np.uint8:
        return frame
    kind = np.issubdtype(frame.dtype, np.floating), np.issubdtype(frame.dtype, np.integer)
    if kind[0] and frame.size and np.all(np.isfinite(frame)) and frame.min() >= 0.0 and frame.max() <= 1.0:
        return np.rint(frame * 255.0).astype(np.uint8)
    if kind[1] and frame.size and frame.min() >= 0 and frame.max() <= 255:
        return frame.astype(np.uint8)
    values = f"values in [{frame.min()}, {frame.max()}]" if frame.size and (kind[0] or kind[1]) else "no numbers"
    raise UserError(f"{task_id} rendered a frame of {frame.dtype} with {values}: a frame is uint8 in 0..255 "
                    f"or floats in [0, 1] (scaled to 0..255)")


# Images as observations: the classic preprocessing pipeline, in this order (each step
# optional but the first and the last two):
#   1. the env's render at size x size from the camera (the env renders at that size:
#      dm_control and MuJoCo directly, fixed-size renderers resized with PIL, which is why
#      Gymnasium's ResizeObservation, an opencv wrapper, is not needed), as the only
#      observation: AddRenderObservation(render_only=True);
#   2. grayscale, one channel: GrayscaleObservation(keep_dim=True);
#   3. binarize: 255 where a value is above the threshold, else 0 (Binarize, below);
#   4. the last `frames` images stacked, the first image repeated at a reset:
#      FrameStackObservation(padding_type="reset");
#   5. channels first: uint8 [frames * channels, size, size], oldest frame first (ChannelsFirst).
# The defaults are the TD-MPC reference's pixels (nicklashansen/tdmpc, cfgs/pixels.yaml and
# src/env.py): 84 x 84 RGB, 3 frames, camera 2 for quadruped and 0 otherwise (Meta-World:
# corner2).
PIXEL_DEFAULTS = {"size": 84, "frames": 3, "grayscale": False, "binarize": None, "camera": None}


class ActionRepeat(gym.Wrapper):
    """Each action `repeat` times, rewards summed, stopping at the episode's end; the info of
    the last step taken (crates/gym/src/action_repeat.rs does the same for state tasks)."""

    def __init__(self, env, repeat):
        super().__init__(env)
        self._repeat = repeat

    def step(self, action):
        total = 0.0
        for _ in range(self._repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


class RenderAt(gym.Wrapper):
    """render() -> the current state as a size x size x 3 uint8 image from `camera`."""

    def __init__(self, env, size, camera, task_id):
        super().__init__(env)
        self._size, self._camera = size, camera
        own = getattr(env.unwrapped, "render_frame", None)
        if own is None and camera is not None:
            raise UserError(f"{task_id}: camera={camera} is not supported: a Gymnasium env renders from its own camera "
                            f"(choose it with the env's own arguments); camera= is for dmc: and mw: tasks")
        self._own, self._task_id = own, task_id

    @property
    def render_mode(self):
        return "rgb_array"

    def render(self):
        if self._own is not None:
            frame = self._own(self._size, self._size, self._camera)
        else:
            frame = self.env.render()
            if frame is None:
                raise UserError(f"{self._task_id} rendered nothing")
        return _resized(frame, self._size, self._size, self._task_id)


class Binarize(gym.ObservationWrapper):
    """255 where a pixel value is above `threshold`, else 0 (Gymnasium has no such wrapper)."""

    def __init__(self, env, threshold):
        super().__init__(env)
        self._threshold = threshold
        self.observation_space = gym.spaces.Box(0, 255, env.observation_space.shape, np.uint8)

    def observation(self, observation):
        return np.where(observation > self._threshold, np.uint8(255), np.uint8(0))


class ChannelsFirst(gym.ObservationWrapper):
    """[frames, H, W, C] -> [frames * C, H, W], oldest frame first, C-contiguous uint8."""

    def __init__(self, env):
        super().__init__(env)
        frames, height, width, channels = env.observation_space.shape
        self.observation_space = gym.spaces.Box(0, 255, (frames * channels, height, width), np.uint8)

    def observation(self, observation):
        frames, height, width, channels = observation.shape
        return np.ascontiguousarray(np.transpose(observation, (0, 3, 1, 2)).reshape(frames * channels, height, width))


def pixel_options(options):
    """The defaults completed with `options` ({name: value}), checked."""
    unknown = set(options) - set(PIXEL_DEFAULTS)
    if unknown:
        raise UserError(f"unknown pixel option(s) {', '.join(sorted(unknown))}; known: {', '.join(PIXEL_DEFAULTS)}")
    return {**PIXEL_DEFAULTS, **options}


def with_pixels(env, task_id, options):
    """`env` observing images through the pipeline above, with `options` (see pixel_options)."""
    o = pixel_options(options)
    env = RenderAt(env, o["size"], o["camera"], task_id)
    try:
        env = gym.wrappers.AddRenderObservation(env, render_only=True)
    except UserError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever stops rendering, the user needs its message
        raise UserError(f"{task_id} cannot render, so it has no pixel observations: {type(e).__name__}: {e}"
                        f"{_gl_hint(e)}") from None
    if o["grayscale"]:
        env = gym.wrappers.GrayscaleObservation(env, keep_dim=True)
    if o["binarize"] is not None:
        env = Binarize(env, o["binarize"])
    env = gym.wrappers.FrameStackObservation(env, o["frames"], padding_type="reset")
    return ChannelsFirst(env)


# The longest episode, in env steps, of an env without a time limit before the bridge calls it
# unending, so that an env that never ends fails with a message instead of hanging a run or
# env-check (DMControl's and Gymnasium's MuJoCo episodes are 1000 steps, Meta-World's 200; an
# env with longer ones registers its max_episode_steps, which lifts this).
UNENDING_EPISODE_STEPS = 10_000


def _time_limit(env):
    """The env's time limit in env steps; None where it has none of its own."""
    if isinstance(env.unwrapped, DMControl):
        return DMC_EPISODE_STEPS
    if isinstance(env.unwrapped, MetaWorldTask):
        return MW_EPISODE_STEPS
    return getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None


def protocol(task_id):
    """What an episode of the task is, for manifests: its length in simulator steps, how
    it ends, how its start is drawn and what success means (action repeat is the Rust side's)."""
    family = task_id.partition(":")[0]
    if family == "mw":
        from importlib.metadata import version

        return {
            "source": "TD-MPC2 repository, tdmpc2/envs/metaworld.py and trainer/online_trainer.py (its results/)",
            "meta_world": f"v3 goal-observable tasks (metaworld {version('metaworld')}, MuJoCo {version('mujoco')})",
            "episode_env_steps": MW_EPISODE_STEPS,
            "episode_end": "truncation (a time limit: TD targets bootstrap through it)",
            "goal_sampling": "a new object and goal position at every reset, from the task's continuous distribution, "
                             "seeded by the episode's seed",
            "after_reset": "one zero-action step, not returned (as the published wrapper)",
            "success": "info['success'] at the last step of the episode",
        }
    if family == "dmc":
        return {"episode_env_steps": DMC_EPISODE_STEPS, "episode_end": "truncation (a time limit)", "success": "none"}
    limit = _time_limit(make(task_id))
    end = "the environment's own termination and time limit" if limit is not None else \
        f"the environment's own termination (no time limit: an episode past {UNENDING_EPISODE_STEPS} env steps fails the run)"
    return {"episode_env_steps": limit, "episode_end": end, "success": "info['success'] where the environment sets it"}


class Bridge:
    """What the Rust side holds: one env, with plain return values that cross pyo3 cheaply.

    reset -> (obs float32[obs_dim], success or None)
    step  -> (obs, reward, terminated, truncated, success or None)
    render -> uint8[height * width * 3] (made with render_size only)
    Made with pixels, observations are uint8[frames * channels * size * size] (channels first).
    """

    def __init__(self, task_id, seed, render_size=None, pixels=None, repeat=1):
        self.env = make(task_id, seed=seed, render_size=render_size, pixels=pixels, repeat=repeat)
        self._task_id, self._t = task_id, 0
        # Env steps per bridge step: a pixel env repeats its actions below the pipeline.
        self._repeat = repeat if pixels is not None else 1
        self._limit = None if _time_limit(self.env) is not None else UNENDING_EPISODE_STEPS
        self._obs = _as_pixels if pixels is not None else _as_obs
        self.env.action_space.seed(seed)
        self._render_size = render_size
        if render_size is not None:
            # Render once now, so that an env that cannot is refused at its making.
            try:
                self.env.reset(seed=seed)
                self.render()
            except UserError:
                raise
            except Exception as e:  # noqa: BLE001 - whatever stops rendering, the user needs its message
                raise UserError(f"{task_id} cannot render: {type(e).__name__}: {e}{_gl_hint(e)}") from None

    def spaces(self):
        return _describe(self.env.observation_space), _describe(self.env.action_space)

    def reset(self, seed):
        obs, info = self.env.reset(seed=seed)
        self._t = 0
        return self._obs(obs), _flag(info)

    def step(self, action):
        # The env is given an element of its action space: an int for Discrete, an array of
        # the Box's dtype and shape (not the list that crosses from Rust).
        space = self.env.action_space
        if isinstance(space, gym.spaces.Discrete):
            action = int(action[0])
        else:
            action = np.asarray(action, dtype=space.dtype).reshape(space.shape)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._t += 1
        if self._limit is not None and self._t * self._repeat >= self._limit and not (terminated or truncated):
            raise UserError(
                f"{self._task_id}: an episode has run {self._t * self._repeat} env steps without ending, and the env has "
                f"no time limit (it was registered without max_episode_steps): training and evaluation need episodes "
                f"that end. Register it with one, gymnasium.register(..., max_episode_steps=N), or end its episodes "
                f"in step() (terminated or truncated)")
        if np.ndim(reward) != 0 and np.size(reward) != 1:
            raise UserError(f"{self._task_id} returned a reward of shape {np.shape(reward)} at step {self._t} of the "
                            f"episode: a reward is one number")
        return self._obs(obs), float(np.asarray(reward).reshape(-1)[0]), bool(terminated), bool(truncated), _flag(info)

    def render(self):
        width, height = self._render_size
        own = getattr(self.env.unwrapped, "render_frame", None)
        frame = own(width, height) if own is not None else self.env.render()
        if frame is None:
            raise UserError(f"{self._task_id} rendered nothing")
        return _resized(frame, width, height, self._task_id).reshape(-1)


def _flag(info):
    success = info.get("success")
    return None if success is None else bool(success)


def _describe(space):
    if isinstance(space, gym.spaces.Discrete):
        return ("discrete", [int(space.n)], [], [])
    if isinstance(space, gym.spaces.Box):
        return (
            "box",
            [int(d) for d in space.shape],
            [float(x) for x in np.asarray(space.low, dtype=np.float64).reshape(-1)],
            [float(x) for x in np.asarray(space.high, dtype=np.float64).reshape(-1)],
        )
    raise TypeError(f"unsupported space {space!r}: only Box and Discrete are bridged")


if __name__ == "__main__":
    for fam in sys.argv[1:] or CATALOGUES:
        print("\n".join(task_ids(fam)))
