"""Gymnasium environments on Rally's Rust simulator.

Observation: the 8 joint positions (m for the two linear axes, rad for J1..J6) and the
ball centre (m), float32, as the policy sees them (after the configured disturbances); with
``history=True`` the policy's window of the last 8 observations, oldest first, shape (8, 11)
(the window starts filled with the episode's first observation).

Action: 8 joint velocity commands in [-1, 1], scaled by the joint velocity limits
(``rally.VELOCITY_LIMITS``); the simulator clamps commands to the limits.

Reward: the trainer's episode return (its reward terms weighted as chosen with ``rewards``
or by an experiment file's stage), given on the episode's last step; every other step's
reward is 0, so the sum of an episode's rewards is the trainer's return for it. The terms
are whole-episode quantities (fractions of steps, the episode's V, A and joint range), which
is why they are not spread over the steps.

Episodes: ``reset(seed=s)`` then resets without a seed run the throws of
``trainer eval --seed s``'s episodes 0, 1, 2, ... (``rally.evaluate`` and ``rally.rollouts``
run the same ones). An episode ends when the ball reaches the floor, lands after a hit or
settles (terminated), or at the time limit of 300 steps (truncated).

Keywords (both classes):
  dist        forehand | full | range:A,B (as ``trainer eval --dist``); default forehand, or
              the experiment stage's ball.
  rewards     dict of term weights (st, ic, bbr, ph, ja, v, a, j, cps, dcps, cpt, dtr,
              landing_bonus, jw, vm, am, jrm); default {"st": 1} or the experiment stage's.
  thresholds  dict over the reward thresholds (an experiment's [rewards] table).
  experiment  path of an experiment TOML file: its [simulator] table, [rewards] thresholds
              and the weights of stage ``stage`` (index or name, default 0).
  simulator   dict over the simulator settings (an experiment's [simulator] table).
  motor       "servo" (the default, acceleration-limited) or "kinematic" (the first
              releases' instantaneous model).
  disturbed   the paper's randomness injection (ball noise, observation and action delays).
  history     observations are the policy's 8-step window.
"""

import numpy as np
from gymnasium import Env, spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector import VectorEnv as _GymVectorEnv
from gymnasium.vector.utils import batch_space

from rally import _rally
from rally._rally import (CONTROL_HZ, EVENT_NAMES, HISTORY_LEN, JOINT_COUNT, OBS_LEN,
                          POSITION_LOWER, POSITION_UPPER, RallyError)


def _keywords(dist, rewards, thresholds, experiment, stage, simulator, motor, disturbed, history):
    return dict(
        dist=dist,
        rewards=None if rewards is None else dict(rewards),
        thresholds=None if thresholds is None else dict(thresholds),
        experiment=None if experiment is None else str(experiment),
        stage=stage,
        simulator=None if simulator is None else dict(simulator),
        motor=motor,
        disturbed=bool(disturbed),
        history=bool(history),
    )


# Observation bounds: the joint limits with a margin for observation noise, and a box around
# the table far larger than any flight before the ball reaches the floor.
_OBS_LOW = np.array([*(np.array(POSITION_LOWER) - 1.0), -1e3, -1e3, -1e3], dtype=np.float32)
_OBS_HIGH = np.array([*(np.array(POSITION_UPPER) + 1.0), 1e3, 1e3, 1e3], dtype=np.float32)


def _spaces(history):
    shape = (HISTORY_LEN, OBS_LEN) if history else (OBS_LEN,)
    low = np.broadcast_to(_OBS_LOW, shape)
    high = np.broadcast_to(_OBS_HIGH, shape)
    observation = spaces.Box(low, high, shape, np.float32)
    action = spaces.Box(-1.0, 1.0, (JOINT_COUNT,), np.float32)
    return shape, observation, action


def decode_events(bits):
    """The event names of a ``VectorEnv`` info["events"] bit mask."""
    return [name for k, name in enumerate(EVENT_NAMES) if int(bits) & (1 << k)]


def _seed(value):
    seed = int(value)
    if not 0 <= seed < 2**64:
        raise RallyError(f"seed must be in 0..2**64, got {seed}")
    return seed


class TableTennisEnv(Env):
    """One simulated episode at a time (module docstring: spaces, reward, keywords)."""

    metadata = {"render_modes": [], "render_fps": CONTROL_HZ}

    def __init__(self, dist=None, *, rewards=None, thresholds=None, experiment=None, stage=None,
                 simulator=None, motor=None, disturbed=False, history=False, render_mode=None):
        if render_mode is not None:
            raise RallyError(f"render_mode {render_mode!r}: TableTennisEnv does not render")
        self._core = _rally.Env(**_keywords(dist, rewards, thresholds, experiment, stage,
                                            simulator, motor, disturbed, history))
        self._shape, self.observation_space, self.action_space = _spaces(history)
        self.render_mode = None
        self._seeded = False

    @property
    def reward_weights(self):
        return self._core.reward_weights

    @property
    def dist(self):
        return self._core.dist

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            seed = _seed(seed)
        super().reset(seed=seed)
        if seed is not None:
            base = seed
        elif not self._seeded:
            base = int(self.np_random.integers(0, 2**63))
        else:
            base = None
        self._seeded = True
        observation = self._core.reset(base)
        return observation.reshape(self._shape), {"episode_seed": np.uint64(self._core.episode_seed)}

    def step(self, action):
        action = np.ascontiguousarray(action, dtype=np.float64)
        if action.ndim != 1:
            raise RallyError(f"action has shape {action.shape}, expected ({JOINT_COUNT},)")
        observation, reward, terminated, truncated, info = self._core.step(action)
        return observation.reshape(self._shape), reward, terminated, truncated, info


class VectorEnv(_GymVectorEnv):
    """``num_envs`` environments stepped together in Rust (both cores), Gymnasium's
    next-step autoreset: the step after an episode's last one resets that environment (its
    action is ignored; reward 0, not terminated, not truncated). Sub-environment i after
    ``reset(seed=s)`` runs exactly what ``TableTennisEnv().reset(seed=s + i)`` and its
    following resets run.

    info (arrays of num_envs, each with its ``_key`` mask): events (bit k: EVENT_NAMES[k]
    this step; ``decode_events``), hit, success, legal_success (of the episode, final on
    its last step), termination (index into TERMINATION_NAMES), steps."""

    metadata = {"render_modes": [], "render_fps": CONTROL_HZ,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs, dist=None, *, rewards=None, thresholds=None, experiment=None,
                 stage=None, simulator=None, motor=None, disturbed=False, history=False,
                 render_mode=None):
        if render_mode is not None:
            raise RallyError(f"render_mode {render_mode!r}: VectorEnv does not render")
        self._core = _rally.VecEnv(int(num_envs), **_keywords(
            dist, rewards, thresholds, experiment, stage, simulator, motor, disturbed, history))
        self.num_envs = int(num_envs)
        self._shape, self.single_observation_space, self.single_action_space = _spaces(history)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        self._seeded = False
        self._mask = np.ones(self.num_envs, dtype=bool)

    @property
    def reward_weights(self):
        return self._core.reward_weights

    def reset(self, *, seed=None, options=None):
        if seed is None or isinstance(seed, (int, np.integer)):
            super().reset(seed=None if seed is None else _seed(seed))
        if seed is None:
            if self._seeded:
                seeds = None
            else:
                base = int(self._np_random.integers(0, 2**63))
                seeds = [base + i for i in range(self.num_envs)]
        elif isinstance(seed, (int, np.integer)):
            seeds = [_seed(seed) + i for i in range(self.num_envs)]
        else:
            seeds = [_seed(s) for s in seed]
        self._seeded = True
        observations = self._core.reset(seeds)
        return observations.reshape(self.num_envs, *self._shape), {}

    def step(self, actions):
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        if actions.ndim != 2:
            raise RallyError(f"actions have shape {actions.shape}, "
                             f"expected ({self.num_envs}, {JOINT_COUNT})")
        observations, rewards, terminated, truncated, info = self._core.step(actions)
        for key in list(info):
            info["_" + key] = self._mask
        return (observations.reshape(self.num_envs, *self._shape), rewards, terminated,
                truncated, info)
