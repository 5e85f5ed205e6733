"""One simulated insertion cell, shared inside one process by a LeRobot robot and a scripted teleoperator.

LeRobot builds the robot (``make_robot_from_config``) and the teleoperator (``make_teleoperator_from_config``)
independently from their own configs and never hands one to the other; its teleoperator API has no observation
argument either (``Teleoperator.get_action()`` takes nothing). The scripted human, however, must read the very
simulation the robot steps, including privileged state that no observation carries (the true port pose). So the
two meet here: a process-local registry of :class:`SimSession` objects keyed by the ``sim_id`` both configs carry
(``--robot.sim_id`` / ``--teleop.sim_id``, default ``sim0``). Why this shape:

- both devices live in the one process LeRobot's CLIs run them in, so no IPC is needed;
- a key (not a module-level singleton) lets several cells coexist in one process (tests, two arms) and turns a
  mismatch into a clear error instead of two halves silently talking to different simulations;
- whichever device connects first creates the session (``lerobot-record`` connects the teleoperator before the
  robot, ``lerobot-rollout`` the robot first), so connection order does not matter.

Lifecycle of a session's episodes (the contract the robot implements,
:mod:`lerobot_prefflow.sim.lerobot_robot.robot`):

- The robot resets itself: LeRobot's ``Robot`` has no reset hook. An episode *finishes* on success or when it has
  taken ``episode_length`` control steps. The next episode starts on the first tick (``begin_tick``) after the
  finished episode has been held for ``hold_steps`` more control steps **and** no observer holds the robot
  (:meth:`SessionObserver.holds_robot`): the scripted human holds it while it corrects, and while a demonstration
  is still being recorded. So a reset never happens during a correction or inside a recorded demo.
- Time: one ``step`` = one ``send_action`` = one control step of the env (1/30 s of simulated time, 16 physics
  substeps). Simulated time advances only on ``step``; LeRobot paces its loop by the wall clock, so when the loop
  runs slower than its fps the simulation simply runs slower than real time. ``steps`` counts control steps since
  the episode's reset; the observation of tick k is the state after k steps (before the tick's action), exactly
  the (observation, action) pairing LeRobot records.
- Observers (the scripted human) get ``on_episode_start`` after every reset, ``on_step`` after every control step
  (including the unrecorded ones: PAUSED ticks, DAgger's follower slide, reset-phase ticks of lerobot-record) and
  ``on_episode_end`` once per episode, on the step that finished it.

This module imports no MuJoCo; the robot creates the env on ``connect()``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

logger = logging.getLogger(__name__)


class SessionObserver(Protocol):
    """What a session notifies (the scripted human implements it)."""

    def on_episode_start(self, session: SimSession) -> None: ...

    def on_step(self, session: SimSession) -> None: ...

    def on_episode_end(self, session: SimSession) -> None: ...

    def holds_robot(self, session: SimSession) -> bool: ...


@dataclass
class SessionTally:
    """What a session did, for the one line a command prints at its end (`PrefflowSimRobot.disconnect`)."""

    episodes: int = 0  # finished episodes
    successes: int = 0
    takeovers: int = 0  # finished corrections of the scripted human
    takeover_frames: int = 0  # the frames it answered during them (what DAgger records as intervention)

    def line(self, sim_id: str) -> str:
        return (f"prefflow_sim[{sim_id}]: {self.episodes} episodes, {self.successes} successes, "
                f"{self.takeovers} takeovers, {self.takeover_frames} takeover frames")


@dataclass
class EpisodeState:
    """The robot's current episode. ``steps`` = control steps since its reset."""

    index: int  # 0, 1, ... in this session
    seed: int
    steps: int = 0
    finished: bool = False
    success: bool = False
    finished_at: int | None = None  # steps when it finished
    # Success is latched: a peg that was seated once counts even if the hold steps pull it out again.


class SimSession:
    """The shared cell: an insertion env, its episode lifecycle and its observers. Thread-safe (one lock)."""

    def __init__(self, sim_id: str):
        self.sim_id = sim_id
        self.env = None  # PrefFlowInsertionEnv, set by attach()
        self.episode: EpisodeState | None = None
        self.episode_length = 300
        self.hold_steps = 0
        self._seed_for: Callable[[int], int] = lambda i: i
        self._observers: list[SessionObserver] = []
        self._obs: dict | None = None
        self.tally = SessionTally()
        self._lock = threading.RLock()

    # ----------------------------------------------------------------- wiring
    @property
    def attached(self) -> bool:
        return self.env is not None

    def attach(self, env, seed_for: Callable[[int], int], episode_length: int, hold_steps: int) -> None:
        """Bind the robot's env (``seed_for(i)`` = seed of episode i) and start episode 0."""
        with self._lock:
            if self.env is not None:
                raise RuntimeError(
                    f"a prefflow_sim robot with sim_id={self.sim_id!r} is already connected in this process; give "
                    "each robot its own --robot.sim_id (and its teleoperator the same --teleop.sim_id)"
                )
            self.env = env
            self._seed_for = seed_for
            self.episode_length = int(episode_length)
            self.hold_steps = int(hold_steps)
            self.episode = None
            self._reset(0)

    def detach(self) -> None:
        with self._lock:
            env, self.env, self.episode, self._obs = self.env, None, None, None
        if env is not None:
            env.close()

    def add_observer(self, observer: SessionObserver) -> None:
        """Register an observer; if an episode is already running it is told about it at once."""
        with self._lock:
            if observer not in self._observers:
                self._observers.append(observer)
            if self.episode is not None:
                observer.on_episode_start(self)

    def remove_observer(self, observer: SessionObserver) -> None:
        with self._lock:
            if observer in self._observers:
                self._observers.remove(observer)

    # ------------------------------------------------------------------- state
    def require_env(self, who: str):
        if self.env is None:
            raise ConnectionError(
                f"{who}: no prefflow_sim robot with sim_id={self.sim_id!r} is connected in this process. Run the "
                "scripted teleoperator with the simulated robot (--robot.type=prefflow_sim) and give both the same "
                "id (--robot.sim_id=X --teleop.sim_id=X; both default to 'sim0')."
            )
        return self.env

    @property
    def observation(self) -> dict:
        """The env observation of the current state (cached: rendered once per step, not per call)."""
        self.require_env("observation")
        return self._obs

    def privileged_state(self) -> dict:
        return self.require_env("privileged_state").privileged_state()

    @property
    def target(self) -> np.ndarray:
        """The target the actuators track now, as an action (detector frame)."""
        return np.asarray(self.require_env("target").target, dtype=np.float32)

    # --------------------------------------------------------------- lifecycle
    def held(self) -> bool:
        return any(o.holds_robot(self) for o in list(self._observers))

    def begin_tick(self) -> bool:
        """Called at the start of every robot tick (``get_observation``): start the next episode if it is due.

        Returns True when it reset the env.
        """
        with self._lock:
            ep = self.episode
            if ep is None or not ep.finished:
                return False
            if ep.steps - ep.finished_at < self.hold_steps or self.held():
                return False
            self._reset(ep.index + 1)
            return True

    def step(self, action: np.ndarray) -> np.ndarray:
        """One control step with ``action`` ([x, y, z, yaw], detector frame); returns the target applied."""
        with self._lock:
            env = self.require_env("send_action")
            ep = self.episode
            obs, _, terminated, _, info = env.step(action)
            self._obs = obs
            ep.steps += 1
            just_finished = False
            if not ep.finished and (terminated or ep.steps >= self.episode_length):
                ep.finished, ep.success, ep.finished_at = True, bool(info["is_success"]), ep.steps
                just_finished = True
                self.tally.episodes += 1
                self.tally.successes += int(ep.success)
                logger.info("prefflow_sim[%s]: episode %d (seed %d) finished after %d steps: %s", self.sim_id,
                            ep.index, ep.seed, ep.steps, "success" if ep.success else "time limit")
            for o in list(self._observers):
                o.on_step(self)
            if just_finished:
                for o in list(self._observers):
                    o.on_episode_end(self)
            return np.asarray(env.target, dtype=np.float32)

    def _reset(self, index: int) -> None:
        seed = int(self._seed_for(index))
        obs, _ = self.env.reset(seed=seed)
        self._obs = obs
        self.episode = EpisodeState(index=index, seed=seed)
        logger.info("prefflow_sim[%s]: episode %d started (seed %d)", self.sim_id, index, seed)
        for o in list(self._observers):
            o.on_episode_start(self)


_REGISTRY: dict[str, SimSession] = {}
_REGISTRY_LOCK = threading.Lock()


def get_session(sim_id: str) -> SimSession:
    """The process's session for ``sim_id``, created on first use (by whichever device connects first)."""
    with _REGISTRY_LOCK:
        session = _REGISTRY.get(sim_id)
        if session is None:
            session = _REGISTRY[sim_id] = SimSession(sim_id)
        return session


def release_session(sim_id: str) -> None:
    """Forget ``sim_id`` once neither device uses it (called on disconnect)."""
    with _REGISTRY_LOCK:
        session = _REGISTRY.get(sim_id)
        if session is not None and not session.attached and not session._observers:
            del _REGISTRY[sim_id]
