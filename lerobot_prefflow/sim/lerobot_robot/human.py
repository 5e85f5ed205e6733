"""The scripted human's decisions: when to demonstrate, when to take over, when to hand back.

:class:`ScriptedHuman` observes the shared simulation every control step (it is a
:class:`~lerobot_prefflow.sim.lerobot_robot.session.SessionObserver`), drives the
:class:`~lerobot_prefflow.sim.expert.ScriptedExpert` whenever LeRobot asks the teleoperator for an action, and tells its
keyboard half what it wants through the link (:mod:`lerobot_prefflow.sim.lerobot_robot.link`). It never talks to
LeRobot directly: LeRobot only ever sees the teleoperator's actions and the keys the driver types.

Two modes (``--teleop.mode``):

``demo`` (``lerobot-record``; the teleoperator is asked for an action on every tick)
    Per episode: the expert is reset as ``prefflow-sim demos`` resets it (same seed, same parameters), then holds
    the start pose until the keyboard half says recording has begun (``{"go": episode}``), then demonstrates. When
    the episode finishes it says ``{"want": "end_demo", "success": ...}`` (the driver ends the recording with ``n``,
    or re-records a failed one with ``r``) and holds the robot, so the robot cannot reset itself inside the
    recorded demo, until the keyboard half heard the recorder close it (``{"closed": episode}``). Without a link it
    starts at once and never holds (``lerobot-record``'s timers alone then decide the episodes).

``takeover`` (``lerobot-rollout --strategy.type=dagger``; asked only while DAgger is CORRECTING)
    The takeover gate of ``prefflow-sim takeovers`` (:class:`~lerobot_prefflow.rollout.gate.TakeoverGate`,
    :class:`~lerobot_prefflow.rollout.gate.GateConfig`) watches every step, with the same rules as
    ``run_takeover_episode``: it is checked while the policy drives, at most ``max_takeovers`` per episode and
    ``cooldown`` steps after a handback. ``reaction_delay`` steps after it fires the human says
    ``{"want": "correct", "reason": ...}``; LeRobot's own latency (space, a tick, tab, a tick) comes on top. The
    first ``get_action`` starts the correction: the expert (``CORRECTION_EXPERT_PARAMS``, seeded from the episode
    seed) restarts from the current state. After at least ``min_segment`` answered actions with the peg engaged
    (depth >= ``handback_depth``, aligned), or ``max_segment`` actions, or when the episode finishes, it says
    ``{"want": "autonomous"}`` and keeps answering until LeRobot stops asking: the correction ends on the first
    control step without a question after the keyboard half heard DAgger leave CORRECTING (without a link: on the
    first step without a question), and it is logged as ``{"event": "correction", ...}``. It holds the robot (no
    reset) from its request until then, and while the keyboard half reports that DAgger is not AUTONOMOUS.

Looking again (``look_again_after`` > 0, takeover mode): after that many answered actions of a correction the
human pauses once (``{"want": "pause"}``: DAgger CORRECTING -> PAUSED) for ``look_again_steps`` control steps, then
continues the same correction (``{"want": "correct", "why": "look_again_done"}``: PAUSED -> CORRECTING), its hand
where it left it. This is the case DAgger's continuous recording cannot mark: PAUSED ticks are not recorded, so the
two parts form one unbroken run of ``intervention = True`` frames (a *join*); in corrections-only mode the pause
ends an episode, so the parts are two episodes. The correction's log lists the pause (``pauses``: [start step, end
step]) and how many actions had been answered when it began (``answers_at_pauses``).

Step convention: ``steps`` is the session episode's control-step count; the gate sees the state after each step
(= the state before the next tick's action), as in ``run_takeover_episode``. A correction's ``frames`` is the
number of actions the human answered; DAgger records one frame per CORRECTING tick, and with
``--strategy.smooth_handover=true`` (LeRobot's default) it asks once more, unrecorded, for the follower's slide.
"""

from __future__ import annotations

import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np

from lerobot_prefflow.rollout.gate import CORRECTION_EXPERT_PARAMS, GateConfig, TakeoverGate
from lerobot_prefflow.sim.expert import ExpertParams, ScriptedExpert, expert_seed
from lerobot_prefflow.sim.lerobot_robot.link import HUMAN_FILE, KEYBOARD_FILE, JsonlTail, JsonlWriter
from lerobot_prefflow.sim.lerobot_robot.session import SimSession

logger = logging.getLogger(__name__)

MODES = ("demo", "takeover")
ENGAGED_ALIGN_SLACK = 3e-4  # as run_takeover_episode's handback test (rollout/episodes.py)


class ScriptedHuman:
    def __init__(self, mode: str, gate: GateConfig | None = None, link_dir: str | Path | None = None,
                 fps: int = 30, look_again_after: int = 0, look_again_steps: int = 10):
        if mode not in MODES:
            raise ValueError(f"unknown scripted-human mode {mode!r}; use one of {', '.join(MODES)}")
        self.mode = mode
        self.gate_cfg = gate or GateConfig()
        self.fps = fps
        self.look_again_after = int(look_again_after)
        self.look_again_steps = int(look_again_steps)
        self.link_dir = Path(link_dir) if link_dir else None
        self._out = JsonlWriter(self.link_dir / HUMAN_FILE) if self.link_dir else None
        self._inbox = JsonlTail(self.link_dir / KEYBOARD_FILE) if self.link_dir else None
        # What the keyboard half heard from LeRobot.
        self._go: set[int] = set()
        self._closed: set[int] = set()
        self.lerobot_phase: str | None = None
        self._exits = 0  # times the keyboard half heard DAgger leave CORRECTING
        self._warned = False
        self.corrections: list[dict] = []
        self._episode = None
        self._episode_index: int | None = None
        self._reset_episode_state()

    def _reset_episode_state(self) -> None:
        self.expert: ScriptedExpert | None = None
        self.gate: TakeoverGate | None = None
        # takeover mode: armed | reacting | requested | correcting | handing_back, and while looking again
        # pausing (asked DAgger to pause) | paused | resuming (asked to correct again)
        self.phase = "armed"
        self.demo_started = False
        self.takeovers = 0
        self._last_end = -(10**9)
        self._due = 0
        self._reason: str | None = None
        self._answers = 0
        self._start_step = 0
        self._unasked_steps = 0
        self._asked = False
        self._pauses: list[list[int]] = []
        self._answers_at_pause: list[int] = []
        self._pause_count = 0
        self._exit_base = 0
        self._exits_needed = 1

    # ------------------------------------------------------------------ link
    def _say(self, **message) -> None:
        if self._out is not None:
            self._out.write(**message)
        elif message.get("want") == "correct" and not self._warned:
            self._warned = True
            logger.warning("scripted human: wants to take over, but nobody types its keys: run the command under "
                           "`python -m lerobot_prefflow.sim.lerobot_robot.keyboard_driver -- ...` with "
                           "--teleop.link_dir=<folder>")
        logger.info("scripted human: %s", message)

    def _hear(self) -> None:
        if self._inbox is None:
            return
        for msg in self._inbox.read_new():
            if "go" in msg:
                self._go.add(int(msg["go"]))
            if "closed" in msg:
                self._closed.add(int(msg["closed"]))
            if "phase" in msg:
                if self.lerobot_phase == "correcting" and msg["phase"] != "correcting":
                    self._exits += 1
                self.lerobot_phase = str(msg["phase"])

    def close(self) -> None:
        if self._out is not None:
            self._out.close()

    # --------------------------------------------------------------- observer
    def on_episode_start(self, session: SimSession) -> None:
        ep = session.episode
        if ep is self._episode:
            return  # told twice (registered while the episode was running)
        self._episode, self._episode_index = ep, ep.index
        self._reset_episode_state()
        spec = session.env.spec_task
        state = session.privileged_state()
        if self.mode == "demo":
            # Exactly as prefflow-sim demos starts its expert (rollout/recording.py, expert.run_expert_episode).
            self.expert = ScriptedExpert(spec, fps=self.fps)
            self.expert.reset(state, seed=expert_seed(ep.seed))
        else:
            # Exactly as run_takeover_episode builds its corrector (rollout/episodes.py).
            params: ExpertParams = CORRECTION_EXPERT_PARAMS
            self.expert = ScriptedExpert(spec, seed=expert_seed(ep.seed), params=params, fps=self.fps)
            self.gate = TakeoverGate(spec, self.gate_cfg)
        self._say(event="episode_start", episode=ep.index, seed=ep.seed)
        if self.mode == "takeover":
            self._watch(session)

    def on_step(self, session: SimSession) -> None:
        if self.mode == "takeover":
            self._watch(session)
        self._asked = False

    def on_episode_end(self, session: SimSession) -> None:
        ep = session.episode
        self._say(event="episode_end", episode=ep.index, seed=ep.seed, success=ep.success, steps=ep.steps)
        if self.mode == "demo":
            self._say(want="end_demo", episode=ep.index, success=ep.success)

    def holds_robot(self, session: SimSession) -> bool:
        self._hear()
        if self.mode == "demo":
            return self._inbox is not None and self.demo_started and self._episode_index not in self._closed
        if self.phase in ("correcting", "handing_back", "pausing", "paused", "resuming"):
            return True
        if self.phase == "requested":
            return self._out is not None  # without a keyboard half nobody will act on the request
        return self.lerobot_phase not in (None, "autonomous")

    # ---------------------------------------------------------------- actions
    def act(self, session: SimSession) -> np.ndarray:
        """The action the human's hand commands now (LeRobot asked the teleoperator)."""
        self._hear()
        ep = session.episode
        state = session.privileged_state()
        if self.mode == "demo":
            if not self.demo_started and (self._inbox is None or ep.index in self._go):
                self.demo_started = True
                self._say(event="demo_start", episode=ep.index, step=ep.steps)
            if not self.demo_started:
                return session.target  # hands still: hold the start pose until recording begins
            return self.expert.act(state)
        if self.phase in ("armed", "reacting", "requested"):
            reason = self._reason if self.phase == "requested" else "external"
            if self.phase != "requested":
                logger.warning("scripted human: asked for an action without having asked to take over (keys "
                               "pressed by someone else?); correcting anyway")
            self._reason = reason
            self.phase = "correcting"
            self._answers = 0
            self._unasked_steps = 0
            self._pauses, self._answers_at_pause = [], []
            self._exit_base, self._exits_needed = self._exits, 1
            self._start_step = ep.steps
            self.takeovers += 1
            self.expert.takeover(state)
            self._say(event="correction_start", episode=ep.index, step=ep.steps, reason=reason)
        if self.phase == "resuming":  # looked again: the same correction goes on, the hand where it was
            self.phase = "correcting"
            self._pauses[-1].append(ep.steps)
        self._asked = True
        self._answers += 1
        return self.expert.act(state)

    # ------------------------------------------------------------ takeover gate
    def _watch(self, session: SimSession) -> None:
        self._hear()
        ep = session.episode
        cfg, spec = self.gate_cfg, session.env.spec_task
        state = session.privileged_state()
        steps = ep.steps
        self.gate.observe(state)
        if self.phase == "handing_back" and self._left_correcting():
            self._end_correction(ep, steps)
            session.tally.takeovers += 1
            session.tally.takeover_frames += self.corrections[-1]["frames"]
        if self.phase in ("correcting", "pausing", "paused", "resuming") and not self._asked:
            self._unasked_steps += 1  # the follower's slide, or a look-again pause
        if self.phase in ("pausing", "paused", "resuming") and ep.finished:
            self.phase = "handing_back"  # the time limit ran out while looking again
            self._say(want="autonomous", episode=ep.index, step=steps, why="finished")
        if self.phase == "pausing" and self._left_correcting():
            self.phase, self._pause_count = "paused", 0
            self._exits_needed += 1  # the correction's end will be one more exit from CORRECTING
            self._pauses.append([steps])
            self._answers_at_pause.append(self._answers)
        if self.phase == "paused":
            self._pause_count += 1
            if self._pause_count >= self.look_again_steps:
                self.phase = "resuming"
                self._say(want="correct", episode=ep.index, step=steps, why="look_again_done")
        if (self.phase == "correcting" and self.look_again_after > 0 and not self._pauses
                and self._answers >= self.look_again_after and not ep.finished):
            self.phase = "pausing"
            self._say(want="pause", episode=ep.index, step=steps, why="look_again")
        if self.phase == "correcting":
            engaged = (state["insertion_depth"] >= cfg.handback_depth
                       and state["misalignment"] <= spec.clearance + ENGAGED_ALIGN_SLACK)
            if (self._answers >= cfg.min_segment and engaged) or self._answers >= cfg.max_segment or ep.finished:
                why = "finished" if ep.finished else "engaged" if engaged else "max_segment"
                self.phase = "handing_back"
                self._say(want="autonomous", episode=ep.index, step=steps, why=why)
        if self.phase == "requested" and ep.finished:
            self.phase = "armed"  # the policy finished the episode before LeRobot handed over: never mind
            self._say(want="autonomous", episode=ep.index, step=steps, why="cancelled")
        if (self.phase == "armed" and not ep.finished and self.takeovers < cfg.max_takeovers
                and steps - self._last_end >= cfg.cooldown):
            reason = self.gate.check(state, steps)
            if reason is not None:
                self.phase, self._due, self._reason = "reacting", steps + cfg.reaction_delay, reason
        if self.phase == "reacting":
            if ep.finished:
                self.phase = "armed"
            elif steps >= self._due:
                self.phase = "requested"
                self._say(want="correct", episode=ep.index, step=steps, reason=self._reason)

    def _left_correcting(self) -> bool:
        """Has DAgger left CORRECTING since the human asked it to (hand back, or pause)?

        With the keyboard half: when it has heard one more ``correcting -> ...`` transition than this correction has
        had so far (its pauses included), and LeRobot did not ask on this step. A step without a question alone is
        not enough: DAgger's follower slide (PAUSED -> CORRECTING with ``smooth_handover``) runs ~31 control steps
        without asking, and a handback decided during it (the episode ran out) would end the correction early.
        Without a link that is all there is to go on.
        """
        if self._asked:
            return False
        if self._inbox is None:
            return True
        return self._exits - self._exit_base >= self._exits_needed

    def _end_correction(self, ep, steps: int) -> None:
        record = {"episode": ep.index, "seed": ep.seed, "reason": self._reason, "start_step": self._start_step,
                  "end_step": steps, "frames": self._answers, "unasked_steps": self._unasked_steps,
                  "pauses": self._pauses, "answers_at_pauses": self._answers_at_pause}
        self.corrections.append(record)
        self._say(event="correction", **record)
        self.phase = "armed"
        self._last_end = steps
        self.gate.reset()

    def describe(self) -> dict:
        return {"mode": self.mode, "gate": asdict(self.gate_cfg), "link": str(self.link_dir) if self.link_dir else None}
