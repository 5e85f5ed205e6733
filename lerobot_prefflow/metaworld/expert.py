"""Meta-World's scripted expert for any v3 task, and one episode driven by it or by a frozen base it takes over.

The expert is Meta-World's own scripted policy for the task (LeRobot's ``TASK_POLICY_MAPPING``), fed the raw
39-D state the env keeps (:attr:`PrefFlowMetaworldEnv.raw_state`). :func:`run_episode` drives one episode with the
expert alone (demos) or with a base that :class:`~.takeover.DisagreementTakeover` hands to the expert.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lerobot_prefflow.metaworld import canonical_task, check_installed
from lerobot_prefflow.metaworld.takeover import DisagreementTakeover

check_installed()

from lerobot.sim.integrations.metaworld import TASK_POLICY_MAPPING  # noqa: E402  (imports metaworld)

RAW_STATE_DIM = 39


class MetaworldExpert:
    """Meta-World's scripted policy for ``task``; ``act(raw_state)`` gives the action the env will apply.

    Meta-World's policies return unbounded proportional moves and the env clips them to [-1, 1]; the clipped action
    is returned, so that what is recorded and compared with the base is what the robot does.
    """

    def __init__(self, task: str):
        self.task = canonical_task(task)
        self.policy = TASK_POLICY_MAPPING[self.task]()

    def act(self, raw_state: np.ndarray) -> np.ndarray:
        state = np.asarray(raw_state, dtype=np.float64)
        if state.shape != (RAW_STATE_DIM,):
            raise ValueError(f"the expert needs Meta-World's raw {RAW_STATE_DIM}-D state (env.unwrapped.raw_state), "
                             f"got shape {state.shape}; LeRobot's `agent_pos` holds only its first 4 numbers")
        with warnings.catch_warnings():  # "Constant(s) may be too high": the clip below is the answer to it
            warnings.filterwarnings("ignore", message="Constant", category=UserWarning)
            action = self.policy.get_action(state)
        return np.clip(action, -1.0, 1.0).astype(np.float32)


class Policy(Protocol):
    """What :func:`run_episode` drives (as the insertion benchmark's): ``reset()``, ``act(obs, task) -> (4,)``."""

    def reset(self) -> None: ...

    def act(self, obs: dict, task: str) -> np.ndarray: ...


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    segments: list[tuple[int, int]] = field(default_factory=list)  # expert's [start, end) steps
    trigger_gaps: list[float] = field(default_factory=list)

    @property
    def expert_steps(self) -> int:
        return sum(end - start for start, end in self.segments)


def run_episode(env, seed: int, policy: Policy | None = None, takeover: DisagreementTakeover | None = None,
                expert: MetaworldExpert | None = None,
                on_frame: Callable[[dict, np.ndarray, bool], None] | None = None) -> EpisodeResult:
    """One episode of ``env`` (``gym.make(GYM_ID, ...)`` or :class:`PrefFlowMetaworldEnv`) from ``seed``.

    Without ``policy`` the expert drives every step (demonstrations). With one, the base drives and ``takeover``
    (default: :class:`DisagreementTakeover`) hands the robot to the expert. ``on_frame(obs, action, intervention)``
    gets the observation before each step and the action applied on it.
    """
    base = env.unwrapped
    expert = expert or MetaworldExpert(base.task)
    if policy is not None:
        takeover = takeover or DisagreementTakeover()
        takeover.reset()
        policy.reset()
    obs, info = env.reset(seed=seed)
    steps, terminated, truncated, was_human = 0, False, False, False
    while not (terminated or truncated):
        expert_action = expert.act(base.raw_state)
        if policy is None:
            action, human = expert_action, True
        else:
            proposal = None
            if not takeover.expert_holds():
                if was_human:
                    policy.reset()  # it replans from the state the expert left
                # Clipped as the env clips it: the action compared with the expert's and recorded is what ran.
                proposal = np.clip(np.asarray(policy.act(obs, base.task_description), np.float32).reshape(-1),
                                   -1.0, 1.0)
            human = takeover.decide(proposal, expert_action)
            action = expert_action if human else proposal
            was_human = human
        if on_frame is not None:
            on_frame(obs, action, human)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
    segments = [(0, steps)] if policy is None else list(takeover.segments)
    return EpisodeResult(seed=seed, success=bool(info.get("is_success", False)), steps=steps, segments=segments,
                         trigger_gaps=[] if policy is None else list(takeover.trigger_gaps))
