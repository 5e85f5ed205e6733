"""``PrefflowSimRobot``: the MuJoCo insertion env as a LeRobot ``Robot`` (``--robot.type=prefflow_sim``).

Features (named so that ``lerobot-rollout`` keeps all of them; its ``build_rollout_context`` keeps only camera
tuples and ``float`` features whose names end in ``.pos`` / ``.vel``, ``lerobot/rollout/context.py``):

- observation: ``x.pos y.pos z.pos yaw.pos`` (peg-tip pose, m / rad) and ``x.vel y.vel z.vel`` (tip velocity,
  m/s), all in the port detector's frame, exactly the env's ``agent_pos`` (``tasks.STATE_NAMES``), plus one
  ``(H, W, 3)`` uint8 image per camera (``wrist``, ``front``, ``side`` → ``observation.images.<name>`` in a
  dataset). LeRobot groups the scalars, in this order, into a 7-dim ``observation.state``.
- action: ``x.pos y.pos z.pos yaw.pos``, the absolute tip target in the detector frame (the env's action).
- One schema (sim v4): datasets recorded here, by ``prefflow-sim demos`` and by ``lerobot-eval
  --env.type=prefflow_insertion`` have the same state and action, so one base serves all three. The wrist force is
  in neither: no name for a force ends in ``.pos``/``.vel`` honestly, and a feature that ``lerobot-record`` keeps
  but ``lerobot-rollout`` drops would give demos and takeovers different states.

Contract:

- MuJoCo is imported and the env built on :meth:`connect`, never on import (LeRobot's plugin discovery imports
  the config module in every ``lerobot-*`` command).
- One tick = ``get_observation()`` then ``send_action()``. ``get_observation`` first lets the session start the
  next episode when it is due (the robot resets itself; :mod:`lerobot_prefflow.sim.lerobot_robot.session` says
  when), then returns the state *before* the tick's action. ``send_action`` runs one control step (1/30 s of
  simulated time) and returns the target the env applied (after its per-step rate limit and workspace clip).
  LeRobot records the action it sent, not this return value; the two differ only when a command outruns the rate
  limit.
- LeRobot's fps must be 30 (``--fps`` / ``--dataset.fps``): simulated time is counted in control steps, and a
  dataset recorded at another rate would mislabel every timestamp.
- Outcomes: LeRobot's rollout records no success, so with ``--robot.results_file`` the robot appends one JSON line
  per finished episode (:class:`EpisodeResults`), and ``--robot.stop_after_episodes=N`` ends the command after N
  (SIGINT to its own process, which LeRobot's ``ProcessSignalHandler`` turns into a clean shutdown).
- Known limitation: when the robot resets itself while the policy drives (``lerobot-rollout`` base / sentry /
  highlight, or DAgger in AUTONOMOUS), the inference engine still holds the old episode's queued actions (sync:
  up to ``n_action_steps`` − 1; RTC: the queue, which also pins the next chunk's prefix as
  ``prev_chunk_left_over``). LeRobot resets the engine only at start, after a DAgger pause
  (PAUSED → AUTONOMOUS) and per episode of ``--strategy.type=episodic``; a ``Robot`` cannot reach it. So the
  first actions of every episode but the first may come from the previous episode's last chunk. See
  docs/recording_sim.md.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from functools import cached_property
from pathlib import Path

import numpy as np
import torch

from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from lerobot_prefflow.quiet import quiet_video_encoders
from lerobot_prefflow.sim.lerobot_robot.config_robot import PrefflowSimRobotConfig
from lerobot_prefflow.sim.lerobot_robot.session import SimSession, get_session, release_session
from lerobot_prefflow.sim.seeds import SEED_BASES
from lerobot_prefflow.sim.tasks import ACTION_NAMES, STATE_NAMES

logger = logging.getLogger(__name__)

STATE_KEYS = STATE_NAMES  # = the env's agent_pos, by name (the simulation's one schema)
ACTION_KEYS = ACTION_NAMES


class EpisodeResults:
    """The outcome of every episode the session finishes, as JSON lines; optionally stops the process after N.

    A session observer (:class:`~lerobot_prefflow.sim.lerobot_robot.session.SessionObserver`) that never holds the
    robot.
    """

    def __init__(self, path: str | None, stop_after: int, describe: dict, append: bool = False):
        self.path = Path(path) if path else None
        if self.path is not None:
            if not append and self.path.is_file() and self.path.stat().st_size > 0:
                raise FileExistsError(
                    f"--robot.results_file={self.path} already holds results of another run; pass a new file, remove "
                    "it, or add --robot.results_append=true to append to it.")
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self.stop_after = int(stop_after)
        self.describe = describe
        self.finished = 0
        self._stopped = False
        self._lock = threading.Lock()

    def on_episode_start(self, session) -> None:
        pass

    def on_step(self, session) -> None:
        pass

    def holds_robot(self, session) -> bool:
        return False

    def on_episode_end(self, session) -> None:
        ep = session.episode
        record = {"episode": ep.index, "seed": ep.seed, "success": ep.success, "steps": ep.finished_at,
                  "time_limit": not ep.success and ep.finished_at >= session.episode_length, "t": time.time(),
                  **self.describe}
        with self._lock:
            self.finished += 1
            if self.path is not None:
                with open(self.path, "a", encoding="utf-8") as fh:  # one whole line per write
                    fh.write(json.dumps(record) + "\n")
            stop = self.stop_after and self.finished >= self.stop_after and not self._stopped
            self._stopped = self._stopped or bool(stop)
        if stop:
            logger.info("prefflow_sim: %d episodes finished (--robot.stop_after_episodes); stopping the command as "
                        "Ctrl-C would", self.finished)
            os.kill(os.getpid(), signal.SIGINT)


def seed_policy_noise(seed: int) -> None:
    """Seed torch's global generator, from which LeRobot's flow policies draw their initial noise."""
    torch.manual_seed(seed)


class PrefflowSimRobot(Robot):
    config_class = PrefflowSimRobotConfig
    name = "prefflow_sim"

    def __init__(self, config: PrefflowSimRobotConfig):
        super().__init__(config)
        self.config = config
        self.session: SimSession | None = None
        self._noise_seeded_for: int | None = None  # the episode whose seed last seeded the policy's noise
        # LeRobot only counts a robot's cameras (image-writer threads); the images come from the env's renderer.
        self.cameras = {name: (config.image_size, config.image_size, 3) for name in config.camera_names}

    # --------------------------------------------------------------- features
    @cached_property
    def observation_features(self) -> dict:
        feats: dict = {key: float for key in STATE_KEYS}
        feats.update(self.cameras)
        return feats

    @cached_property
    def action_features(self) -> dict:
        return {key: float for key in ACTION_KEYS}

    # ------------------------------------------------------------- connection
    @property
    def is_connected(self) -> bool:
        return self.session is not None and self.session.attached

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:  # a simulation needs none
        pass

    def configure(self) -> None:
        pass

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        # Logged so that a run shows the contract held: nothing imported MuJoCo before the robot connected.
        logger.info("prefflow_sim: MuJoCo %s before connect()",
                    "was already imported" if "mujoco" in sys.modules else "not imported")
        try:
            from lerobot_prefflow.sim.env import PrefFlowInsertionEnv  # imports MuJoCo: only now
        except ImportError as err:
            raise ImportError(f"{self}: the simulated robot needs MuJoCo ({err}); install lerobot_policy_prefflow's "
                              "dependencies (`pip install mujoco>=3.3`).") from err
        quiet_video_encoders()  # LeRobot records this robot's cameras: no encoder banners per episode
        cfg = self.config
        env = PrefFlowInsertionEnv(task=cfg.task, split=cfg.split, image_size=cfg.image_size,
                                   cameras=tuple(cfg.camera_names))
        base = SEED_BASES[cfg.seeds] + cfg.seed_offset
        session = get_session(cfg.sim_id)
        session.attach(env, seed_for=lambda i: base + i, episode_length=cfg.episode_length,
                       hold_steps=cfg.hold_steps)
        self.session = session
        self.results = None
        if cfg.results_file or cfg.stop_after_episodes:
            self.results = EpisodeResults(cfg.results_file, cfg.stop_after_episodes,
                                          {"task": cfg.task, "split": cfg.split, "seeds": cfg.seeds,
                                           "sim_id": cfg.sim_id}, append=cfg.results_append)
            session.add_observer(self.results)
        logger.info("%s connected: task %s, split %s, %d px, cameras %s, seeds from %d", self, cfg.task, cfg.split,
                    cfg.image_size, list(cfg.camera_names), base)

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if getattr(self, "results", None) is not None:
            self.session.remove_observer(self.results)
        logger.info(self.session.tally.line(self.config.sim_id))  # what the command did, in one line
        self.session.detach()
        release_session(self.config.sim_id)
        self.session = None

    # -------------------------------------------------------------------- I/O
    def _require(self) -> SimSession:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected; call connect() first")
        return self.session

    def get_observation(self) -> dict:
        session = self._require()
        session.begin_tick()
        episode = session.episode
        if self.config.seed_policy_noise and episode.index != self._noise_seeded_for:
            # here, not at the reset: the policy's next draw follows this observation, whatever it drew before
            seed_policy_noise(episode.seed)
            self._noise_seeded_for = episode.index
        obs = session.observation
        state = np.asarray(obs["agent_pos"], dtype=np.float32)
        out = {key: float(state[i]) for i, key in enumerate(STATE_KEYS)}
        for cam in self.config.camera_names:
            out[cam] = obs["pixels"][cam]
        return out

    def send_action(self, action: dict) -> dict:
        session = self._require()
        missing = [k for k in ACTION_KEYS if k not in action]
        if missing:
            raise KeyError(f"{self}: action is missing {missing}; it needs {list(ACTION_KEYS)} (absolute peg-tip "
                           f"target, detector frame) and got {sorted(action)}")
        target = np.array([float(action[k]) for k in ACTION_KEYS], dtype=np.float64)
        applied = session.step(target)
        return {k: float(applied[i]) for i, k in enumerate(ACTION_KEYS)}
