"""Rally's robot table tennis from Python.

- ``TableTennisEnv``: one simulated episode at a time, a Gymnasium ``Env``
  (registered as ``Rally/TableTennis-v0``).
- ``VectorEnv``: N environments stepped in Rust in one call, a Gymnasium ``VectorEnv``.
- ``Policy``: a policy blob's Rust forward pass; ``load_policy`` / ``save_policy``: blobs
  as PyTorch modules (needs torch).
- ``evaluate``: ``trainer eval`` through the binding; ``rollouts``: the trainer's own
  episodes of a blob.

Errors from the Rust side are ``RallyError`` (a ``ValueError``) with Rust's message.
"""

import json as _json

import gymnasium as _gym

from rally._rally import (
    ACCELERATION_LIMITS,
    CONTROL_HZ,
    EVENT_NAMES,
    HISTORY_LEN,
    JOINT_COUNT,
    JOINT_NAMES,
    OBS_LEN,
    POSITION_LOWER,
    POSITION_UPPER,
    TERMINATION_NAMES,
    VELOCITY_LIMITS,
    Policy,
    RallyError,
)
from rally._rally import rollouts as _rollouts
from rally.env import TableTennisEnv, VectorEnv

ENV_ID = "Rally/TableTennis-v0"


def evaluate(path, dist="forehand", episodes=2500, seed=0, *, config=None, disturbed=False,
             action_filter_hz=None, threads=0):
    """``trainer eval --json`` of the blob at ``path``: the same episodes, the same numbers
    (success, hit, legal_success, jerk, accel, vel, joint_range, ...) as a dict."""
    text = _rally_evaluate(str(path), dist, int(episodes), int(seed),
                           None if config is None else str(config), bool(disturbed),
                           action_filter_hz, int(threads))
    return _json.loads(text)


def rollouts(path, episodes, seed, **env_kwargs):
    """The blob's episodes k = 0..episodes-1 after ``TableTennisEnv(**env_kwargs).reset(seed=seed)``,
    run by the trainer's Rust worker: one dict per episode (episode_return, hit, success,
    legal_success, steps, terms)."""
    return _rollouts(str(path), int(episodes), int(seed), **env_kwargs)


def _torch_policy():
    try:
        from rally import torch_policy
    except ModuleNotFoundError as error:
        if error.name != "torch":
            raise
        raise ModuleNotFoundError("rally.load_policy and rally.save_policy need PyTorch "
                                  "(pip install torch)", name="torch") from error
    return torch_policy


def load_policy(path):
    """The blob at ``path`` as a PyTorch module (``RallyCnn`` or ``RallyMlp``) with its weights."""
    return _torch_policy().load_policy(path)


def save_policy(module, path):
    """Writes ``module`` (from ``load_policy`` or built with ``RallyCnn`` / ``RallyMlp``) as a
    blob the Rust side loads; returns its content hash."""
    return _torch_policy().save_policy(module, path)


from rally._rally import evaluate_json as _rally_evaluate  # noqa: E402

if ENV_ID not in _gym.registry:
    _gym.register(
        id=ENV_ID,
        entry_point="rally.env:TableTennisEnv",
        vector_entry_point="rally.env:VectorEnv",
    )

__all__ = [
    "ACCELERATION_LIMITS", "CONTROL_HZ", "ENV_ID", "EVENT_NAMES", "HISTORY_LEN", "JOINT_COUNT",
    "JOINT_NAMES", "OBS_LEN", "POSITION_LOWER", "POSITION_UPPER", "TERMINATION_NAMES",
    "VELOCITY_LIMITS", "Policy", "RallyError", "TableTennisEnv", "VectorEnv", "evaluate",
    "load_policy", "rollouts", "save_policy",
]
