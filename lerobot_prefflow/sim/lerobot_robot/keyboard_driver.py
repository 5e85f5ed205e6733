"""The scripted human's fingers and ears: run a LeRobot CLI in a pseudo-terminal and type its keys.

    python -m lerobot_prefflow.sim.lerobot_robot.keyboard_driver [--timeout=600] [--episodes=N] [--log=FILE] \\
        [--summary=FILE] -- lerobot-record  --robot.type=prefflow_sim --teleop.type=prefflow_scripted \\
           --teleop.link_dir=DIR ...
    python -m lerobot_prefflow.sim.lerobot_robot.keyboard_driver --episodes=3 \\
        -- lerobot-rollout --strategy.type=dagger --teleop.type=prefflow_scripted --teleop.mode=takeover \\
           --teleop.link_dir=DIR ...

``python lerobot_prefflow/sim/lerobot_robot/keyboard_driver.py ...`` (the file) does the same and starts in
milliseconds: it then imports only the standard library and ``link.py``, not the package (whose ``__init__`` imports
LeRobot). The old paths (``lerobot_prefflow.sim.keyboard_driver``, as a module or a file) still run this driver.

Why a pseudo-terminal: with no display (``DISPLAY``/``WAYLAND_DISPLAY`` unset; the driver unsets both for the
child) LeRobot reads its keys from the controlling TTY (``lerobot/utils/keyboard_input.py``
``create_key_listener`` → ``TerminalKeyListener`` on ``sys.stdin``), and with no TTY it has no keys at all, so no
takeover could ever start. The driver gives the CLI a pty as stdin/stdout/stderr, reads everything it prints (its
log lines are what the human "hears"), and writes key bytes into the pty as a person's keyboard would. Nothing in
LeRobot is patched or imported.

What it types, and when (the hands' wishes arrive through the link, :mod:`lerobot_prefflow.sim.lerobot_robot.link`):

``lerobot-record`` (``--teleop.mode=demo``)
    ``Recording episode n`` heard and the human's episode fresh → ``{"go": episode}``. The human's
    ``end_demo`` → ``n`` (keep) if it succeeded, ``r`` (re-record) if not. ``Reset the environment`` /
    ``Stop recording`` heard → ``{"closed": episode}`` (the robot may now reset itself); a demo that LeRobot's
    ``episode_time_s`` cut short is re-recorded (``r``). In the reset phase, the human's next ``episode_start`` (the
    robot has reset) → ``n`` to end the reset phase early. A recording that began before the robot had reset (the
    reset phase ran out) would start with the old scene, so it is re-recorded (``r``).
``lerobot-rollout --strategy.type=dagger`` (``--teleop.mode=takeover``)
    The driver keeps DAgger's phase (heard from ``Phase transition: a -> b``) moving toward what the human wants
    (``correct`` / ``autonomous`` / ``pause``):
    AUTONOMOUS -space-> PAUSED -tab-> CORRECTING -tab-> PAUSED -space-> AUTONOMOUS (``--strategy.keyboard.*`` keys
    are read from the command). One key at a time, each after LeRobot logged the previous transition: DAgger keeps
    one pending request and checks it against the current phase when the key arrives, so a ``tab`` typed before the
    pause was applied would be dropped. Every transition heard is passed on as ``{"phase": ...}``. With
    ``--episodes=N`` it presses ``esc`` (stop) once the robot has finished N episodes and DAgger is AUTONOMOUS; in
    corrections-only mode LeRobot also stops by itself after ``--dataset.num_episodes`` corrections.

Keys are typed only after LeRobot logged that its terminal listener runs (before that the terminal is still in
line mode and a key would wait for Enter). The driver exits with the CLI's exit code, or 3 when the protocol failed
(no keyboard listener, a key LeRobot did not act on within ``--ack_timeout``, or ``--timeout``: then the CLI is
interrupted with SIGINT so that LeRobot still saves and finalizes its dataset).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

if __package__:
    from .link import HUMAN_FILE, KEYBOARD_FILE, JsonlTail, JsonlWriter
else:  # run as a file (`python lerobot_prefflow/sim/lerobot_robot/keyboard_driver.py -- ...`): import only the
    # stdlib-only link module next to it, not the package, whose __init__ imports LeRobot's policy configs (~20 s of
    # start-up)
    from link import HUMAN_FILE, KEYBOARD_FILE, JsonlTail, JsonlWriter  # type: ignore[no-redef]

# What LeRobot 0.7.1 prints (file:line in src/lerobot/; re-read from 0.7.1's source, unchanged since 0.6.1 but for
# line numbers; lerobot-rollout's episodic strategy prints the same reset/re-record/stop lines as lerobot-record).
LISTENER_READY = "Using terminal keyboard input"  # utils/keyboard_input.py:388
NO_LISTENER = "Keyboard controls unavailable"  # utils/keyboard_input.py:392
RECORDING = re.compile(r"Recording episode (\d+)")  # scripts/lerobot_record.py:490 (log_say before record_loop)
RESET_PHASE = "Reset the environment"  # scripts/lerobot_record.py (log_say before the reset loop)
RERECORD = "Re-record episode"
STOP_RECORDING = "Stop recording"  # scripts/lerobot_record.py (finally)
DAGGER_STARTED = re.compile(r"DAgger (continuous|corrections-only) recording started")  # rollout/strategies/dagger.py:382, 572
TRANSITION = re.compile(r"Phase transition: (\w+) -> (\w+)")  # rollout/strategies/dagger.py:750 (_apply_transition)
CORRECTION_SAVED = re.compile(r"Correction (\d+)/(\d+) saved")  # rollout/strategies/dagger.py:621

KEY_BYTES = {"space": b" ", "tab": b"\t", "enter": b"\r", "esc": b"\x1b", "right": b"\x1b[C", "left": b"\x1b[D"}
EXIT_PROTOCOL = 3


class ProtocolError(RuntimeError):
    pass


def _arg(cmd: list[str], name: str) -> str | None:
    """The value of ``--name=value`` / ``--name value`` in a LeRobot command line (last one wins)."""
    value = None
    for i, a in enumerate(cmd):
        if a.startswith(f"--{name}="):
            value = a.split("=", 1)[1]
        elif a == f"--{name}" and i + 1 < len(cmd):
            value = cmd[i + 1]
    return value


def _key_bytes(name: str) -> bytes:
    if name in KEY_BYTES:
        return KEY_BYTES[name]
    if len(name) == 1:
        return name.encode()
    raise ValueError(f"cannot type key {name!r}")


class Terminal:
    """A child process whose stdin/stdout/stderr are one pseudo-terminal."""

    def __init__(self, cmd: list[str], log_path: Path | None, echo: bool, env: dict | None = None):
        import pty  # POSIX only: the module still imports (and --help runs) where pty does not

        self.master, slave = pty.openpty()
        env = dict(os.environ if env is None else env)
        env.pop("DISPLAY", None)  # a display would make LeRobot use pynput, which reads the real keyboard
        env.pop("WAYLAND_DISPLAY", None)
        env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc = subprocess.Popen(cmd, stdin=slave, stdout=slave, stderr=slave, env=env, close_fds=True,
                                     start_new_session=True)
        os.close(slave)
        self._buf = b""
        self._log = open(log_path, "wb") if log_path else None  # noqa: SIM115
        self._echo = echo
        self.eof = False

    def read_lines(self, timeout: float) -> list[str]:
        """Complete lines printed within ``timeout`` seconds (``\\r`` progress redraws count as line ends)."""
        if self.eof:
            time.sleep(timeout)
            return []
        ready, _, _ = select.select([self.master], [], [], timeout)
        if not ready:
            return []
        try:
            data = os.read(self.master, 65536)
        except OSError:  # EIO: the child closed the terminal
            data = b""
        if not data:
            self.eof = True
            data = b"\n"
        if self._log:
            self._log.write(data)
            self._log.flush()
        if self._echo:
            sys.stdout.buffer.write(data)
            sys.stdout.flush()
        self._buf += data
        parts = re.split(rb"\r\n|\n|\r", self._buf)
        self._buf = parts.pop()
        return [p.decode(errors="replace") for p in parts if p.strip()]

    def type(self, name: str) -> None:
        os.write(self.master, _key_bytes(name))
        if name == "esc":
            time.sleep(0.1)  # a lone ESC: LeRobot waits 20 ms for a following byte before calling it "esc"

    def interrupt(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGINT)

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        os.close(self.master)
        if self._log:
            self._log.close()


class Operator:
    """Common part: the link, the key log, the listener gate."""

    def __init__(self, term: Terminal, link: Path, ack_timeout: float):
        self.term = term
        self.hands = JsonlTail(link / HUMAN_FILE)
        self.to_hands = JsonlWriter(link / KEYBOARD_FILE)
        self.ack_timeout = ack_timeout
        self.listener = False
        self.keys: list[dict] = []
        self.heard: list[dict] = []
        self.t0 = time.time()

    def press(self, key: str, why: str) -> None:
        if not self.listener:
            raise ProtocolError(f"wanted to press {key!r} ({why}) before LeRobot's terminal listener started")
        self.term.type(key)
        self.keys.append({"t": round(time.time() - self.t0, 3), "key": key, "why": why})

    def tell(self, **message) -> None:
        self.to_hands.write(**message)
        self.heard.append(message)

    def on_line(self, line: str) -> None:
        if LISTENER_READY in line:
            self.listener = True
        if NO_LISTENER in line:
            raise ProtocolError("LeRobot found no keyboard (no display and stdin is not a terminal); the driver's "
                                "pseudo-terminal did not reach it")

    def on_hand(self, msg: dict) -> None:  # pragma: no cover - overridden
        pass

    def tick(self) -> None:
        pass

    def summary(self) -> dict:
        return {"keys": self.keys, "told_hands": self.heard}


class RecordOperator(Operator):
    """Types ``lerobot-record``'s keys for a demonstrating human (see the module docstring)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.recorder = "idle"  # idle | recording | resetting | stopped
        self.recording_for: int | None = None  # the human's episode the current recording holds
        self.ended: set[int] = set()  # episodes whose recording we ended with n or r
        self.fresh: int | None = None  # the human's latest episode, reset but not yet given a go
        self.reset_key_sent = False  # at most one key per reset phase (n, or r which also ends it)
        self.recordings: list[dict] = []

    def on_line(self, line: str) -> None:
        super().on_line(line)
        m = RECORDING.search(line)
        if m:
            self.recorder = "recording"
            entry = {"dataset_episode": int(m.group(1)), "episode": self.fresh}
            self.recordings.append(entry)
            if self.fresh is not None:
                self.recording_for, self.fresh = self.fresh, None
                self.tell(go=self.recording_for)
            else:  # the robot has not reset yet (the reset phase ran out): this would record the old scene
                self.recording_for = None
                entry["kept"] = False
                self.press("r", "recording began before the robot reset; re-record it")
        elif RESET_PHASE in line or STOP_RECORDING in line:
            stopping = STOP_RECORDING in line
            ep, self.recording_for = self.recording_for, None
            self.recorder = "stopped" if stopping else "resetting"
            self.reset_key_sent = False
            if ep is not None:
                self.tell(closed=ep)
                if ep not in self.ended and not stopping:
                    self.recordings[-1]["kept"] = False
                    self.press("r", f"--dataset.episode_time_s cut demo {ep} short; re-record it")
                    self.reset_key_sent = True
            if not stopping:
                self._end_reset_if_ready()

    def on_hand(self, msg: dict) -> None:
        if msg.get("event") == "episode_start":
            self.fresh = int(msg["episode"])
            if self.recorder == "resetting":
                self._end_reset_if_ready()
        if msg.get("want") == "end_demo":
            ep = int(msg["episode"])
            if self.recorder == "recording" and self.recording_for == ep and ep not in self.ended:
                self.ended.add(ep)
                ok = bool(msg.get("success"))
                self.recordings[-1]["kept"] = ok
                self.press("n" if ok else "r", f"demo {ep} {'succeeded' if ok else 'failed'}")

    def _end_reset_if_ready(self) -> None:
        if self.fresh is not None and not self.reset_key_sent:
            self.press("n", f"the robot reset (episode {self.fresh}); end the reset phase")
            self.reset_key_sent = True

    def summary(self) -> dict:
        return {**super().summary(), "recordings": self.recordings}


class DaggerOperator(Operator):
    """Types DAgger's keys for a correcting human (see the module docstring)."""

    NEXT = {  # (phase, wanted phase) -> key role
        ("autonomous", "correcting"): "pause_resume",
        ("paused", "correcting"): "correction",
        ("correcting", "autonomous"): "correction",
        ("paused", "autonomous"): "pause_resume",
        ("correcting", "paused"): "correction",
        ("autonomous", "paused"): "pause_resume",
    }
    WANTS = {"correct": "correcting", "autonomous": "autonomous", "pause": "paused"}

    def __init__(self, term, link, ack_timeout, cmd: list[str], episodes: int | None):
        super().__init__(term, link, ack_timeout)
        self.key_for = {
            "pause_resume": _arg(cmd, "strategy.keyboard.pause_resume") or "space",
            "correction": _arg(cmd, "strategy.keyboard.correction") or "tab",
        }
        self.started = False
        self.phase = "autonomous"
        self.wanted = "autonomous"
        self.awaiting: float | None = None
        self.episodes_done = 0
        self.stop_after = episodes
        self.stopping = False
        self.transitions: list[dict] = []
        self.corrections_saved = 0

    def on_line(self, line: str) -> None:
        super().on_line(line)
        if DAGGER_STARTED.search(line):
            self.started = True
            self.tell(phase=self.phase)
        m = TRANSITION.search(line)
        if m:
            old, new = m.group(1), m.group(2)
            self.phase, self.awaiting = new, None
            self.transitions.append({"t": round(time.time() - self.t0, 3), "from": old, "to": new})
            self.tell(phase=new)
        if CORRECTION_SAVED.search(line):
            self.corrections_saved += 1

    def on_hand(self, msg: dict) -> None:
        if msg.get("want") in self.WANTS:
            self.wanted = self.WANTS[msg["want"]]
        if msg.get("event") == "episode_end":
            self.episodes_done += 1

    def tick(self) -> None:
        if not (self.started and self.listener) or self.stopping:
            return
        if self.awaiting is not None:
            if time.time() - self.awaiting > self.ack_timeout:
                raise ProtocolError(f"LeRobot did not act on a key within {self.ack_timeout:.0f} s (DAgger phase "
                                    f"{self.phase}, wanted {self.wanted})")
            return
        if self.phase != self.wanted:
            role = self.NEXT[(self.phase, self.wanted)]
            self.press(self.key_for[role], f"{role}: {self.phase} -> toward {self.wanted}")
            self.awaiting = time.time()
            return
        if (self.stop_after is not None and self.episodes_done >= self.stop_after and self.phase == "autonomous"):
            self.press("esc", f"{self.episodes_done} episodes done; stop the session")
            self.stopping = True

    def summary(self) -> dict:
        return {**super().summary(), "transitions": self.transitions, "episodes_done": self.episodes_done,
                "corrections_saved": self.corrections_saved}


def check_command(cmd: list[str]) -> tuple[str, Path]:
    """('record' | 'dagger', link folder) of a LeRobot command line, or a clear error."""
    if not cmd:
        raise SystemExit("keyboard_driver: give the LeRobot command after `--`, e.g. `python -m "
                         "lerobot_prefflow.sim.lerobot_robot.keyboard_driver -- lerobot-record "
                         "--robot.type=prefflow_sim ...`")
    words = " ".join(Path(c).name for c in cmd[:3])
    if "lerobot-record" in words or "lerobot_record" in words:
        kind, mode = "record", "demo"
    elif "lerobot-rollout" in words or "lerobot_rollout" in words:
        kind, mode = "dagger", "takeover"
        if _arg(cmd, "strategy.type") != "dagger":
            raise SystemExit("keyboard_driver: lerobot-rollout needs --strategy.type=dagger (only DAgger takes "
                             "keyboard takeovers)")
        if (_arg(cmd, "strategy.input_device") or "keyboard") != "keyboard":
            raise SystemExit("keyboard_driver: --strategy.input_device must be keyboard (the driver types keys)")
    else:
        raise SystemExit(f"keyboard_driver: cannot tell what {cmd[0]!r} is; run lerobot-record or lerobot-rollout")
    if _arg(cmd, "teleop.type") != "prefflow_scripted":
        raise SystemExit("keyboard_driver: the command needs --teleop.type=prefflow_scripted (the scripted human "
                         "whose keys this driver types)")
    if (_arg(cmd, "teleop.mode") or "demo") != mode:
        raise SystemExit(f"keyboard_driver: {kind} needs --teleop.mode={mode}")
    link = _arg(cmd, "teleop.link_dir")
    if not link:
        raise SystemExit("keyboard_driver: add --teleop.link_dir=<folder> to the command: the scripted human "
                         "tells the driver through it when to press keys")
    root = _arg(cmd, "dataset.root")
    if root and Path(root).exists() and (_arg(cmd, "resume") or "false").lower() != "true":
        # LeRobot would stop with a bare FileExistsError after connecting; a failed run leaves its folder behind
        raise SystemExit(f"keyboard_driver: --dataset.root={root} already exists (an earlier run's dataset, perhaps "
                         f"one that failed). Add --resume=true to record more episodes into it, or remove it "
                         f"(rm -r {root}) to start over.")
    if kind == "dagger" and (_arg(cmd, "strategy.smooth_handover") or "true").lower() != "false":
        print("keyboard_driver: note: without --strategy.smooth_handover=false DAgger slides the robot to the "
              "scripted teleoperator for ~1 s, unrecorded, before every correction (the teleoperator is "
              "non-actuated and needs no slide).", file=sys.stderr)
    return kind, Path(link)


def drive(cmd: list[str], timeout: float = 600.0, episodes: int | None = None, log: Path | None = None,
          ack_timeout: float = 10.0, echo: bool = False, env: dict | None = None) -> dict:
    """Run ``cmd`` under a pty and type its keys. Returns a summary (``returncode``, ``error``, ``keys``, and per
    CLI ``recordings`` or ``transitions``). ``env``: the child's environment (default: this process's)."""
    kind, link = check_command(cmd)
    link.mkdir(parents=True, exist_ok=True)
    for name in (HUMAN_FILE, KEYBOARD_FILE):  # this session owns the link; stale messages would mislead both halves
        (link / name).unlink(missing_ok=True)
    if log is not None:
        Path(log).parent.mkdir(parents=True, exist_ok=True)
    term = Terminal(cmd, log, echo, env)
    op = (RecordOperator(term, link, ack_timeout) if kind == "record"
          else DaggerOperator(term, link, ack_timeout, cmd, episodes))
    error, deadline = None, time.time() + timeout
    try:
        while True:
            lines = term.read_lines(0.01)
            # The hands' messages first: whatever they say was written before the lines read with them were printed
            # or is independent of them (e.g. the robot's reset comes before LeRobot's `Recording episode n`).
            for msg in op.hands.read_new():
                op.on_hand(msg)
            for line in lines:
                op.on_line(line)
            op.tick()
            if term.eof and term.proc.poll() is not None:
                break
            if time.time() > deadline:
                raise ProtocolError(f"the session ran past --timeout={timeout:.0f} s")
    except ProtocolError as err:
        error = str(err)
        term.interrupt()
        while term.proc.poll() is None and time.time() < deadline + 60:
            term.read_lines(0.05)
    finally:
        term.close()
    out = {"command": kind, "returncode": term.proc.returncode, "error": error, **op.summary()}
    return out


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" not in argv:
        raise SystemExit(__doc__)
    split = argv.index("--")
    parser = argparse.ArgumentParser(prog="python -m lerobot_prefflow.sim.lerobot_robot.keyboard_driver")
    parser.add_argument("--timeout", type=float, default=600.0, help="stop the session after this many seconds")
    parser.add_argument("--episodes", type=int, default=None,
                        help="DAgger: press esc once the robot finished this many episodes")
    parser.add_argument("--ack_timeout", type=float, default=10.0,
                        help="seconds LeRobot may take to act on a key")
    parser.add_argument("--log", type=Path, default=None, help="write everything the CLI printed here")
    parser.add_argument("--summary", type=Path, default=None, help="write the session summary (JSON) here")
    parser.add_argument("--quiet", action="store_true", help="do not echo the CLI's output")
    args = parser.parse_args(argv[:split])
    result = drive(argv[split + 1:], timeout=args.timeout, episodes=args.episodes, log=args.log,
                   ack_timeout=args.ack_timeout, echo=not args.quiet)
    if args.summary:
        args.summary.parent.mkdir(parents=True, exist_ok=True)
        args.summary.write_text(json.dumps(result, indent=1))
    if result["error"]:
        print(f"keyboard_driver: error: {result['error']}", file=sys.stderr)
        return EXIT_PROTOCOL
    print(f"keyboard_driver: {result['command']} exited with {result['returncode']}; "
          f"{len(result['keys'])} keys typed", file=sys.stderr)
    return int(result["returncode"] or 0)


if __name__ == "__main__":
    sys.exit(main())
