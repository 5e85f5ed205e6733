"""Moved (issue 32): the keyboard driver now lives in :mod:`lerobot_prefflow.sim.lerobot_robot.keyboard_driver`.

This module re-exports it and keeps the old ways to run it working:
``python -m lerobot_prefflow.sim.keyboard_driver -- ...`` and ``python lerobot_prefflow/sim/keyboard_driver.py -- ...``
(run as a file it imports only the standard library and the driver's stdlib-only ``link`` module, as the driver
itself does, not the package).
"""

from __future__ import annotations

import sys

if __package__:
    from lerobot_prefflow.sim.lerobot_robot.keyboard_driver import (  # noqa: F401
        CORRECTION_SAVED,
        DAGGER_STARTED,
        EXIT_PROTOCOL,
        KEY_BYTES,
        LISTENER_READY,
        NO_LISTENER,
        RECORDING,
        RERECORD,
        RESET_PHASE,
        STOP_RECORDING,
        TRANSITION,
        DaggerOperator,
        Operator,
        ProtocolError,
        RecordOperator,
        Terminal,
        _arg,
        _key_bytes,
        check_command,
        drive,
        main,
    )
else:  # run as a file: the driver's folder goes first on the path, so `link` is the driver's own, not this folder's
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent / "lerobot_robot"))
    from keyboard_driver import main  # type: ignore[no-redef]

if __name__ == "__main__":
    sys.exit(main())
