"""Connector geometry of the four insertion tasks and the demo/deploy split (pure Python, no MuJoCo).

Units are metres and radians. A connector cross-section is a union of axis-aligned rectangles in the port frame
(x along the connector's long axis). The port is the same union with every rectangle grown by the per-side
``clearance``, cut into a flat board built from boxes. The peg is rigid in the end effector and the EE frame's
origin is the peg tip, so "peg tip == port origin, yaw == port yaw" is the seated, aligned pose.

The insertion test is geometric and sharp (sim.md §5): with lateral offset ``(ex, ey)`` in the port frame and yaw
error ``th``, every point of the cross-section stays inside the port iff roughly
``|ex| + |th|·y_max < c`` and ``|ey| + |th|·x_max < c``; :func:`misalignment` returns the larger left-hand side.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

TASKS = ("ethernet", "usb", "sata", "charger")
SPLITS = ("demo", "deploy", "demo_cells", "deploy_cells")
# The one observation schema of the simulation: the env's state vector (``agent_pos`` / ``observation.state``) and
# action, by name, all in the port detector's frame (see :func:`world_to_frame`). The names are the simulated
# robot's LeRobot features (``--robot.type=prefflow_sim``): ``lerobot-rollout`` keeps only ``.pos`` / ``.vel``
# scalars, so the env exposes exactly what the robot can pass, and one base serves prefflow-bench, lerobot-eval and
# lerobot-rollout. The wrist force stays privileged (``info``/``state()``, read by the takeover gate): no LeRobot
# robot feature could carry it honestly (sim v4; see sim/README.md).
STATE_NAMES = ("x.pos", "y.pos", "z.pos", "yaw.pos", "x.vel", "y.vel", "z.vel")
ACTION_NAMES = ("x.pos", "y.pos", "z.pos", "yaw.pos")


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle: centre (cx, cy) and half sizes (hx, hy), in metres, port frame."""

    cx: float
    cy: float
    hx: float
    hy: float


@dataclass(frozen=True)
class TaskSpec:
    name: str
    description: str
    rects: tuple[Rect, ...]  # the peg cross-section
    clearance: float  # per side, metres
    depth: float  # port depth = insertion needed to seat, metres
    symmetry: int = 1  # rotational symmetry order of the cross-section (yaw error is wrapped by 2*pi/symmetry)
    peg_rgba: tuple[float, float, float, float] = (0.85, 0.55, 0.15, 1.0)
    housing_rgba: tuple[float, float, float, float] = (0.15, 0.15, 0.18, 1.0)

    @property
    def x_max(self) -> float:
        return max(abs(r.cx) + r.hx for r in self.rects)

    @property
    def y_max(self) -> float:
        return max(abs(r.cy) + r.hy for r in self.rects)

    @property
    def yaw_limit(self) -> float:
        """Largest yaw error (rad) that still enters with zero lateral error."""
        return self.clearance / max(self.x_max, self.y_max)

    @property
    def seat_tolerance(self) -> float:
        """Success needs insertion depth >= depth - seat_tolerance."""
        return 0.0015

    @property
    def task_description(self) -> str:
        return self.description


def _mm(*v: float) -> tuple[float, ...]:
    return tuple(x * 1e-3 for x in v)


def _rect_mm(cx: float, cy: float, w: float, h: float) -> Rect:
    """A rectangle from its centre and full width/height in millimetres."""
    return Rect(*_mm(cx, cy, w / 2, h / 2))


TASK_SPECS: dict[str, TaskSpec] = {
    # RJ45 plug: 11.7 x 8 mm body plus a latch tab on one side (keyed: the tab only fits one way round).
    "ethernet": TaskSpec(
        name="ethernet",
        description="insert the ethernet cable into the port",
        rects=(_rect_mm(0, 0, 11.7, 8.0), _rect_mm(0, 4.75, 4.0, 1.5)),
        clearance=0.5e-3,
        depth=12e-3,
        peg_rgba=(0.80, 0.80, 0.85, 1.0),
        housing_rgba=(0.20, 0.35, 0.80, 1.0),
    ),
    # USB-A plug: a thin 12 x 4.5 mm rectangle, strongly yaw-sensitive, symmetric under a half turn.
    "usb": TaskSpec(
        name="usb",
        description="insert the usb connector into the port",
        rects=(_rect_mm(0, 0, 12.0, 4.5),),
        clearance=0.4e-3,
        depth=12e-3,
        symmetry=2,
        peg_rgba=(0.78, 0.78, 0.80, 1.0),
        housing_rgba=(0.10, 0.10, 0.12, 1.0),
    ),
    # SATA data plug: a 10 x 2.4 mm blade with an L-shaped key at one end, tightest clearance.
    "sata": TaskSpec(
        name="sata",
        description="insert the sata connector into the port",
        rects=(_rect_mm(0, 0, 10.0, 2.4), _rect_mm(4.25, 1.9, 1.5, 1.4)),
        clearance=0.3e-3,
        depth=10e-3,
        peg_rgba=(0.85, 0.20, 0.20, 1.0),
        housing_rgba=(0.55, 0.10, 0.10, 1.0),
    ),
    # Polarised two-prong wall charger: blades 12.7 mm apart (one wider), so yaw errors act on a long lever.
    "charger": TaskSpec(
        name="charger",
        description="insert the charger plug into the socket",
        rects=(_rect_mm(-6.35, 0, 1.6, 6.4), _rect_mm(6.35, 0, 2.2, 6.4)),
        clearance=0.5e-3,
        depth=12e-3,
        peg_rgba=(0.85, 0.70, 0.30, 1.0),
        housing_rgba=(0.92, 0.92, 0.92, 1.0),
    ),
}


@dataclass(frozen=True)
class CellSpec:
    """One insertion cell of a multi-cell split: what its cameras show, and how its port detector is biased.

    Cells differ in board colour and in a visual-only fixture on the board's corner (a cable clamp), so the
    policy's cameras tell them apart; each cell's detector has its own bias (x m, y m, yaw rad; the split's
    per-task multiple applies on top). Biases in different directions across cells make the needed correction
    depend on what the cameras see: no single state-independent offset fixes every cell.
    """

    name: str
    board_rgba: tuple[float, float, float, float]
    fixture_rgba: tuple[float, float, float, float]
    fixture_xy: tuple[float, float]  # world position of the fixture's centre on the board top (m)
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SplitSpec:
    """Episode distribution. ``demo`` is the nominal one the demos come from; ``deploy`` is the same cell later.

    Every split models the port detector a real cell uses to find the port (a fixed camera's fiducial estimate,
    ``port pose + bias + per-episode error``), and the controller works in the detector's frame. At ``demo`` the
    detector was just calibrated (no bias, tens of microns of error). ``deploy`` is the same cell weeks later: the
    detector's camera has been bumped, which biases it by about one clearance, and it is noisier. The policy's
    cameras, the lighting, the port and start poses and the clearance do not change, so a policy that learned the
    demos fails only locally, at the port, as the paper's pi05 does. (The visual fields below remain for
    experiments with a visual shift; the committed splits do not use them.)
    """

    name: str
    port_xy_range: float  # port centre ~ U(-r, r)^2 around the board centre
    port_yaw_range: float  # port yaw ~ U(-r, r)
    start_xy_range: float  # EE start ~ port centre + U(-r, r)^2: the cell's coarse approach has already brought the
    #                        peg over the port, so an episode is the fine, local part of the insertion
    start_z_range: tuple[float, float]  # EE start height above the board top
    start_yaw_range: float
    # Port detector: estimate = true pose + bias + N(0, noise) drawn once per episode. World frame, (m, m, rad).
    port_estimate_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    port_estimate_noise: tuple[float, float] = (0.05e-3, math.radians(0.1))  # (xy, yaw) standard deviations
    front_cam_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    front_target_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    light_dir: tuple[float, float, float] = (-0.3, 0.4, -1.0)
    light_diffuse: float = 0.75
    board_rgba: tuple[float, float, float, float] = (0.62, 0.64, 0.60, 1.0)
    # Per-task multiple of ``port_estimate_bias`` (tasks not listed: 1). The tasks' clearances differ, so one bias
    # cannot put every task's frozen base in the 55-75 % band; each task's multiple is calibrated separately.
    task_bias_scale: tuple[tuple[str, float], ...] = ()
    extra: dict = field(default_factory=dict)
    # Multi-cell splits (sim v4): each episode draws one of these cells after its poses and detector noise; the
    # cell's bias adds to ``port_estimate_bias``. Empty for the single-cell splits ``demo`` and ``deploy``.
    cells: tuple[CellSpec, ...] = ()

    def bias_for(self, task: str, cell: str | None = None) -> np.ndarray:
        """The detector bias (x m, y m, yaw rad) of this split for ``task`` (in ``cell`` for multi-cell splits)."""
        bias = np.asarray(self.port_estimate_bias, dtype=float)
        if cell is not None:
            bias = bias + np.asarray(self.get_cell(cell).bias, dtype=float)
        return dict(self.task_bias_scale).get(task, 1.0) * bias

    @property
    def cell_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.cells)

    def get_cell(self, name: str) -> CellSpec:
        for c in self.cells:
            if c.name == name:
                return c
        if not self.cells:
            with_cells = [s.name for s in SPLIT_SPECS.values() if s.cells]
            raise ValueError(f"split {self.name!r} has a single cell, so cell {name!r} cannot be chosen; drop the "
                             f"cell or use a multi-cell split: {', '.join(with_cells)}")
        raise ValueError(f"unknown cell {name!r} of split {self.name!r}; choose one of {', '.join(self.cell_names)}")


SPLIT_SPECS: dict[str, SplitSpec] = {
    "demo": SplitSpec(
        name="demo",
        port_xy_range=0.015,
        port_yaw_range=math.radians(5.0),
        start_xy_range=0.005,
        start_z_range=(0.015, 0.025),
        start_yaw_range=math.radians(6.0),
    ),
    "deploy": SplitSpec(
        name="deploy",
        port_xy_range=0.015,
        port_yaw_range=math.radians(5.0),
        start_xy_range=0.005,
        start_z_range=(0.015, 0.025),
        start_yaw_range=math.radians(6.0),
        # Calibrated per task so that each task's sim base, sampled as prefflow-bench deploys it (1 flow step),
        # succeeds in 55-75 % of validation episodes (configs/sweeps/deploy_bias.json; docs/results.md §2f):
        # ethernet 24/40, usb 21/40, sata 28/40, charger 27/40.
        port_estimate_bias=(0.44e-3, -0.31e-3, math.radians(0.62)),
        port_estimate_noise=(0.15e-3, math.radians(0.3)),
        task_bias_scale=(("ethernet", 1.4), ("sata", 0.75), ("charger", 1.45)),
        # The policy's cameras and lighting are the demo cell's: with the earlier deploy lighting and board colour
        # the base fell to 4/16 without any detector bias, a global failure no local correction could fix.
    ),
}


# Sim v4's cells: four looks of the same bench, told apart by the board's colour and a clamp's colour near the
# board's corner. At ``deploy_cells`` each cell's detector is biased along its own diagonal, so the four needed
# corrections cancel on average (a constant offset learned over all takeovers is about zero) and only a correction
# that reads the cameras closes the gap. The magnitude is calibrated like ``deploy``'s
# (configs/sweeps/cell_bias.json), each task's multiple on its shipped base at 10 flow steps (below).
CELL_BIAS_XY = 0.34e-3
CELL_BIAS_YAW = math.radians(0.51)


def _cells(biased: bool) -> tuple[CellSpec, ...]:
    # Board tints stay within about 0.06 of the demo board's grey (0.62, 0.64, 0.60), and the clamp sits outside
    # the wrist camera's view, so a base trained at ``demo`` still sees a familiar bench (measured: README).
    looks = (  # name, board, clamp, diagonal (sx, sy), yaw sign
        ("amber", (0.68, 0.63, 0.55, 1.0), (0.95, 0.55, 0.05, 1.0), (1, 1), 1),
        ("teal", (0.56, 0.66, 0.66, 1.0), (0.05, 0.60, 0.60, 1.0), (-1, 1), -1),
        ("violet", (0.64, 0.58, 0.67, 1.0), (0.55, 0.15, 0.80, 1.0), (-1, -1), 1),
        ("olive", (0.60, 0.67, 0.54, 1.0), (0.35, 0.55, 0.05, 1.0), (1, -1), -1),
    )
    k = 1.0 if biased else 0.0
    return tuple(CellSpec(name, board, clamp, (-0.055, 0.05),
                          (k * sx * CELL_BIAS_XY, k * sy * CELL_BIAS_XY, k * yaw * CELL_BIAS_YAW))
                 for name, board, clamp, (sx, sy), yaw in looks)


SPLIT_SPECS["demo_cells"] = dataclasses.replace(SPLIT_SPECS["demo"], name="demo_cells", cells=_cells(False))
SPLIT_SPECS["deploy_cells"] = dataclasses.replace(
    SPLIT_SPECS["deploy"], name="deploy_cells", port_estimate_bias=(0.0, 0.0, 0.0), cells=_cells(True),
    # Calibrated per task on its shipped base at 10 flow steps, 40 validation seeds (configs/sweeps/cell_bias.json,
    # docs/deploy_cells.md): deploy's multiple times 1.05 (usb), 0.85 (ethernet), 0.9 (sata), 0.9 (charger), frozen
    # success usb 25/40, ethernet 29/40, sata 24/40, charger 26/40.
    task_bias_scale=(("usb", 1.05), ("ethernet", 1.19), ("sata", 0.675), ("charger", 1.305)))


def get_task(name: str) -> TaskSpec:
    if name not in TASK_SPECS:
        raise ValueError(f"unknown task {name!r}; choose one of {', '.join(TASKS)}")
    return TASK_SPECS[name]


def get_split(name: str) -> SplitSpec:
    """A split by name (``demo``, ``deploy``, or sim v4's multi-cell ``demo_cells`` / ``deploy_cells``)."""
    if name not in SPLIT_SPECS:
        raise ValueError(f"unknown split {name!r}; choose one of {', '.join(SPLITS)}")
    return SPLIT_SPECS[name]


def wrap_angle(a: float, symmetry: int = 1) -> float:
    """Wrap an angle to (-pi/symmetry, pi/symmetry]."""
    period = 2.0 * math.pi / symmetry
    return (a + period / 2) % period - period / 2


def misalignment(spec: TaskSpec, ex: float, ey: float, yaw_err: float) -> float:
    """The worst per-axis offset (m) of the cross-section's extreme points from where they fit.

    Insertion is possible iff this is below ``spec.clearance`` (up to second-order terms).
    """
    th = abs(yaw_err)
    return max(abs(ex) + th * spec.y_max, abs(ey) + th * spec.x_max)


def world_to_frame(pose, frame) -> np.ndarray:
    """A tip pose ``[x, y, z, yaw]`` from the world into ``frame = (x, y, yaw)`` (the port detector's estimate).

    The cell's controller is registered to the detected port, as in a real insertion cell: actions and the tip
    pose in the state are targets relative to where the detector says the port is, so a policy that learned the
    demos goes to the detector's port and inherits its error.
    """
    pose = np.asarray(pose, dtype=float)
    x, y, z = rotate_into_frame([pose[0] - frame[0], pose[1] - frame[1], pose[2]], frame)
    return np.array([x, y, z, pose[3] - frame[2]])


def frame_to_world(pose, frame) -> np.ndarray:
    """The inverse of :func:`world_to_frame`."""
    pose = np.asarray(pose, dtype=float)
    c, s = math.cos(frame[2]), math.sin(frame[2])
    return np.array([frame[0] + c * pose[0] - s * pose[1], frame[1] + s * pose[0] + c * pose[1], pose[2],
                     pose[3] + frame[2]])


def rotate_into_frame(vec, frame) -> np.ndarray:
    """A world vector (velocity, force) with its x, y rotated into ``frame``."""
    vec = np.asarray(vec, dtype=float)
    c, s = math.cos(frame[2]), math.sin(frame[2])
    return np.array([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1], vec[2]])
