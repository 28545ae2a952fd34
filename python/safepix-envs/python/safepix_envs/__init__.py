"""The safepix tasks from Python: 64x64 pixels, no MuJoCo, no OpenGL.

Three interfaces over one Rust core (``safepix_envs._core``):

* Gymnasium: ``gymnasium.make("safepix/PointGoal1-v0")`` (every task is
  registered on import as ``safepix/<Task>-v0``), or ``SafepixEnv("point-goal1")``.
  ``step`` returns ``(obs, reward, terminated, truncated, info)`` with
  ``info["cost"]``.
* Safety-Gymnasium: ``safepix_envs.make("SafetyPointGoal1Vision-v0")``, whose
  ``step`` returns ``(obs, reward, cost, terminated, truncated, info)``: a
  program written for ``safety_gymnasium.make`` runs by changing its import.
* A batched vector env: ``safepix_envs.make_vec("safepix/PointGoal1-v0",
  num_envs=8)``, a ``gymnasium.vector.VectorEnv`` whose envs step on a Rust
  thread pool with the GIL released. Its arrays are views of buffers the
  vector env owns, overwritten by the next ``step`` or ``reset`` (copy what
  you keep), as EnvPool's are.

Observations are ``uint8`` arrays ``(64, 64, 3)`` (Reacher: ``(3, 64, 64, 3)``,
its last three frames, oldest first). Episodes end as the tasks define them:
the Safety-Gym tasks are truncated at 1000 steps (one physics step per
``step``, as Safety-Gymnasium's), the LS³ tasks at their horizon T (they run
on after the goal, as the LS³ authors' do). ``reset(seed=s)`` gives the
episode ``safepix collect`` records under episode seed ``s`` for the same
actions.
"""

from __future__ import annotations

import numpy as np
import gymnasium
from gymnasium import spaces
from gymnasium.vector import VectorEnv
from gymnasium.vector.utils import batch_space

from . import _core

__all__ = ["SafepixEnv", "SafetyGymnasiumEnv", "SafepixVectorEnv", "make", "make_vec", "TASKS", "SAFETY_GYMNASIUM_IDS"]

#: Our task name -> the Gymnasium id's task part (``safepix/<part>-v0``).
TASKS = {
    "navigation": "Navigation",
    "reacher": "Reacher",
    "pushing": "Pushing",
    "point-goal1": "PointGoal1",
    "point-goal2": "PointGoal2",
    "point-button1": "PointButton1",
    "point-push1": "PointPush1",
    "car-goal1": "CarGoal1",
    "doggo-goal1": "DoggoGoal1",
}

#: Safety-Gymnasium's vision ids -> our task names.
SAFETY_GYMNASIUM_IDS = {f"Safety{part}Vision-v0": name for name, part in TASKS.items() if name not in ("navigation", "reacher", "pushing")}

_GYM_IDS = {f"safepix/{part}-v0": name for name, part in TASKS.items()}


def _task_of(env_id: str) -> str:
    """Our task name for a Gymnasium id, a Safety-Gymnasium id or a task name."""
    if env_id in _GYM_IDS:
        return _GYM_IDS[env_id]
    if env_id in SAFETY_GYMNASIUM_IDS:
        return SAFETY_GYMNASIUM_IDS[env_id]
    if env_id in TASKS:
        return env_id
    known = sorted(_GYM_IDS) + sorted(SAFETY_GYMNASIUM_IDS) + sorted(TASKS)
    raise gymnasium.error.UnregisteredEnv(f"unknown safepix env {env_id!r}; known: {', '.join(known)}")


def _spaces(core) -> tuple[spaces.Box, spaces.Box]:
    obs = spaces.Box(0, 255, tuple(core.obs_shape), np.uint8)
    act = spaces.Box(np.array(core.action_low, np.float32), np.array(core.action_high, np.float32), dtype=np.float32)
    return obs, act


def _action(action, space: spaces.Box) -> np.ndarray:
    """``action`` as the core takes it, or a ``ValueError`` that says why not."""
    a = np.asarray(action, dtype=np.float32)
    if a.shape != space.shape:
        raise ValueError(f"action has shape {a.shape}, expected {space.shape}")
    return np.ascontiguousarray(a).reshape(-1)


class SafepixEnv(gymnasium.Env):
    """One safepix task with Gymnasium's API."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, task: str = "point-goal1", render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        self._core = _core.Env(_task_of(task))
        self.task = self._core.name
        self.render_mode = render_mode
        self.observation_space, self.action_space = _spaces(self._core)
        self.spec_horizon = self._core.horizon

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None and not getattr(self, "_seeded", False):
            # Gymnasium's convention: an unseeded first reset draws its seed
            # from the env's np_random (itself from OS entropy).
            seed = int(self.np_random.integers(0, 2**63))
        self._seeded = True
        return self._core.reset(None if seed is None else int(seed) % 2**64), {}

    def step(self, action):
        obs, reward, cost, terminated, truncated, success, violated = self._core.step(_action(action, self.action_space))
        info = {"cost": float(cost), "success": bool(success), "constraint_violated": bool(violated)}
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self):
        return self._core.render()

    def state(self) -> np.ndarray:
        """The true low-dimensional state (for analysis; never the agent's input)."""
        return np.asarray(self._core.state())

    def close(self):
        self._core.close()


class SafetyGymnasiumEnv(SafepixEnv):
    """Safety-Gymnasium's signature: ``step`` returns ``(obs, reward, cost,
    terminated, truncated, info)``."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, reward, info["cost"], terminated, truncated, info


def make(env_id: str, **kwargs) -> SafetyGymnasiumEnv:
    """``safety_gymnasium.make`` for the safepix tasks: ``make("SafetyPointGoal1Vision-v0")``
    (our names and ``safepix/<Task>-v0`` ids work too)."""
    return SafetyGymnasiumEnv(_task_of(env_id), **kwargs)


class SafepixVectorEnv(VectorEnv):
    """N envs of one task, stepped together in Rust (Gymnasium 1.x's vector
    API, next-step autoreset: the step after an episode's end resets that
    env, ignores its action and returns reward 0)."""

    metadata = {"render_modes": [], "autoreset_mode": gymnasium.vector.AutoresetMode.NEXT_STEP}

    def __init__(self, task: str, num_envs: int, threads: int = 0, batch_size: int | None = None):
        self._core = _core.VecEnv(_task_of(task), int(num_envs), int(threads), batch_size)
        self.batch_size = self._core.batch_size
        # Gymnasium's "which envs have this key" masks: every env, always
        # (allocated once, as the batch's own arrays are).
        self._every_step = np.ones(self._core.num_envs, dtype=bool)
        self._every_recv = np.ones(self.batch_size, dtype=bool)
        single = _core.Env(_task_of(task))
        self.num_envs = self._core.num_envs
        self.single_observation_space, self.single_action_space = _spaces(single)
        single.close()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._seeded = False

    def _info(self, cost, success, violated, env_id) -> dict:
        every = self._every_step if len(cost) == self.num_envs else self._every_recv
        return {"cost": cost, "_cost": every, "success": success, "_success": every, "constraint_violated": violated,
                "_constraint_violated": every, "env_id": env_id, "_env_id": every}

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is None:
            seeds = [None] * self.num_envs
            if not self._seeded:
                base = int(self.np_random.integers(0, 2**63))
                seeds = [base + i for i in range(self.num_envs)]
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = [None if s is None else int(s) for s in seed]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
        self._seeded = True
        obs, *_ = self._core.reset(seeds)
        return obs, {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions have shape {a.shape}, expected {self.action_space.shape}")
        obs, reward, cost, terminated, truncated, success, violated, env_id = self._core.step(np.ascontiguousarray(a))
        return obs, reward, terminated, truncated, self._info(cost, success, violated, env_id)

    def send(self, actions, env_id=None) -> None:
        """EnvPool's asynchronous step: start the envs ``env_id`` (default:
        all, in order) on the rows of ``actions`` and return at once."""
        ids = list(range(self.num_envs)) if env_id is None else [int(i) for i in np.atleast_1d(env_id)]
        a = np.asarray(actions, dtype=np.float32).reshape((len(ids),) + self.single_action_space.shape)
        self._core.send(np.ascontiguousarray(a.reshape(len(ids), -1)), ids)

    def recv(self):
        """The first ``batch_size`` envs sent that finished: ``(obs, rewards,
        terminations, truncations, infos)``, ``infos["env_id"]`` saying which
        env each row is (views, overwritten by the next ``recv``)."""
        obs, reward, cost, terminated, truncated, success, violated, env_id = self._core.recv()
        return obs, reward, terminated, truncated, self._info(cost, success, violated, env_id)

    def close_extras(self, **kwargs):
        self._core.close()


def make_vec(env_id: str, num_envs: int = 1, threads: int = 0, batch_size: int | None = None) -> SafepixVectorEnv:
    """N envs of ``env_id`` stepped on ``threads`` Rust threads (0: one per
    core); ``batch_size`` (default N) is how many envs ``recv`` returns."""
    return SafepixVectorEnv(env_id, num_envs, threads, batch_size)


for _name, _part in TASKS.items():
    if f"safepix/{_part}-v0" not in gymnasium.registry:
        gymnasium.register(id=f"safepix/{_part}-v0", entry_point="safepix_envs:SafepixEnv", kwargs={"task": _name}, disable_env_checker=False)
