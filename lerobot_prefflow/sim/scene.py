"""MJCF generation for the insertion scene (pure Python string building; no meshes, no textures).

World layout (metres): the board's top surface is the plane z = 0 and its nominal centre is the origin. The board
is a mocap body, so a reset can move it without recompiling. The end effector has 3 world-aligned slide joints and
a yaw hinge (in that order, so ``qpos[:3]`` is the peg tip in world coordinates and ``qpos[3]`` its yaw), driven
by position actuators; gravity is off. The peg is a jointless child body so a ``force`` sensor reads the wrist
force. Collision filtering: board geoms have contype 1 / conaffinity 0 and peg geoms contype 0 / conaffinity 1, so
only peg-board pairs are tested; everything else is visual.
"""

from __future__ import annotations

import math

import numpy as np

from lerobot_prefflow.sim.tasks import Rect, SplitSpec, TaskSpec

CONTROL_HZ = 30
SUBSTEPS = 16
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)

BOARD_HALF = 0.10  # board half size; the workspace never leaves it, so the tip can only go below z=0 in the port
WORKSPACE_LO = np.array([-0.07, -0.07, -0.02, -1.2])
WORKSPACE_HI = np.array([0.07, 0.07, 0.12, 1.2])
HOUSING_HEIGHT = 0.018
PEG_EXTRA = 0.003  # peg length beyond the port depth: the housing stops this far above the board when seated

CAMERAS = ("wrist", "front", "side")

# Camera placements: (position, look-at target, fovy). The wrist camera lives in the EE frame.
FRONT_CAM = ((0.0, -0.11, 0.10), (0.0, 0.0, 0.01), 45.0)
SIDE_CAM = ((0.12, 0.025, 0.075), (0.0, 0.0, 0.01), 45.0)
WRIST_CAM = ((0.0, -0.045, 0.045), (0.0, 0.0, -0.003), 60.0)


def _f(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def look_at_xyaxes(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MuJoCo ``xyaxes`` for a camera at ``pos`` looking at ``target`` (a camera looks along its -z)."""
    pos, target, up = (np.asarray(v, dtype=float) for v in (pos, target, up))
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return _f(np.concatenate([x, y]))


def port_rects(spec: TaskSpec) -> list[Rect]:
    c = spec.clearance
    return [Rect(r.cx, r.cy, r.hx + c, r.hy + c) for r in spec.rects]


def board_boxes(holes: list[Rect], half: float = BOARD_HALF) -> list[tuple[float, float, float, float]]:
    """Cover the square [-half, half]^2 minus the union of ``holes`` with axis-aligned boxes (cx, cy, hx, hy).

    A grid on every hole edge, cells outside all holes merged into runs along x and then identical runs along y.
    """
    xs = sorted({-half, half, *(r.cx - r.hx for r in holes), *(r.cx + r.hx for r in holes)})
    ys = sorted({-half, half, *(r.cy - r.hy for r in holes), *(r.cy + r.hy for r in holes)})

    def solid(i: int, j: int) -> bool:
        mx, my = (xs[i] + xs[i + 1]) / 2, (ys[j] + ys[j + 1]) / 2
        return not any(abs(mx - r.cx) < r.hx and abs(my - r.cy) < r.hy for r in holes)

    rows: list[list[tuple[int, int]]] = []  # per y-strip: runs [i0, i1) of solid cells
    for j in range(len(ys) - 1):
        runs, i = [], 0
        while i < len(xs) - 1:
            if solid(i, j):
                i0 = i
                while i < len(xs) - 1 and solid(i, j):
                    i += 1
                runs.append((i0, i))
            else:
                i += 1
        rows.append(runs)

    boxes = []
    open_runs: dict[tuple[int, int], int] = {}  # run -> first row
    for j in range(len(rows) + 1):
        current = set(rows[j]) if j < len(rows) else set()
        for run in list(open_runs):
            if run not in current:
                j0 = open_runs.pop(run)
                x0, x1, y0, y1 = xs[run[0]], xs[run[1]], ys[j0], ys[j]
                boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 2, (y1 - y0) / 2))
        for run in current:
            open_runs.setdefault(run, j)
    return boxes


def build_mjcf(spec: TaskSpec, split: SplitSpec, image_size: tuple[int, int] = (64, 64)) -> str:
    """The scene's MJCF for one task and split. ``image_size`` = (height, width) sets the offscreen buffer."""
    h, w = image_size
    depth = spec.depth
    peg_len = depth + PEG_EXTRA
    fric = "0.3 0.005 0.0001"
    contact = 'solref="0.004 1" solimp="0.95 0.99 0.001"'

    # --- board (mocap) ---
    board = []
    for i, (cx, cy, hx, hy) in enumerate(board_boxes(port_rects(spec))):
        board.append(
            f'<geom name="wall{i}" type="box" pos="{_f([cx, cy, -depth / 2])}" size="{_f([hx, hy, depth / 2])}" '
            f'material="board" contype="1" conaffinity="0" friction="{fric}" {contact}/>'
        )
    board.append(
        f'<geom name="bottom" type="box" pos="0 0 {-depth - 0.005:.6g}" size="{BOARD_HALF} {BOARD_HALF} 0.005" '
        f'material="bottom" contype="1" conaffinity="0" friction="{fric}" {contact}/>'
    )
    # A thin visual bezel around the port so the cameras can see where it is (no collision).
    for i, r in enumerate(port_rects(spec)):
        m = 0.0025
        for k, (dx, dy, sx, sy) in enumerate(
            [(0, r.hy + m / 2, r.hx + m, m / 2), (0, -r.hy - m / 2, r.hx + m, m / 2),
             (r.hx + m / 2, 0, m / 2, r.hy), (-r.hx - m / 2, 0, m / 2, r.hy)]
        ):
            board.append(
                f'<geom name="bezel{i}_{k}" type="box" pos="{_f([r.cx + dx, r.cy + dy, 0.00015])}" '
                f'size="{_f([sx, sy, 0.00015])}" material="bezel" contype="0" conaffinity="0"/>'
            )
    # A marker line on the +x side (points along the port's long axis; breaks the visual symmetry).
    board.append(
        f'<geom name="marker" type="box" pos="{_f([spec.x_max + 0.008, 0, 0.00015])}" size="0.003 0.0008 0.00015" '
        f'material="bezel" contype="0" conaffinity="0"/>'
    )

    # --- peg (rigid in the EE) ---
    peg = []
    for i, r in enumerate(spec.rects):
        peg.append(
            f'<geom name="peg{i}" type="box" pos="{_f([r.cx, r.cy, peg_len / 2])}" size="{_f([r.hx, r.hy, peg_len / 2])}" '
            f'material="peg" contype="0" conaffinity="1" friction="{fric}" {contact}/>'
        )
    hx, hy = spec.x_max + 0.003, spec.y_max + 0.003
    peg.append(
        f'<geom name="housing" type="box" pos="0 0 {peg_len + HOUSING_HEIGHT / 2:.6g}" '
        f'size="{hx:.6g} {hy:.6g} {HOUSING_HEIGHT / 2:.6g}" material="housing" contype="0" conaffinity="1" '
        f'friction="{fric}" {contact}/>'
    )
    flange_z = peg_len + HOUSING_HEIGHT + 0.035
    fpos, ftarget, ffov = FRONT_CAM
    fpos = np.add(fpos, split.front_cam_offset)
    ftarget = np.add(ftarget, split.front_target_offset)
    spos, starget, sfov = SIDE_CAM
    wpos, wtarget, wfov = WRIST_CAM
    # Multi-cell splits: a visual-only clamp near the board's corner, recoloured per episode with the board
    # (env.reset); fixed in the world, so it never moves with the port. Single-cell splits keep their exact MJCF.
    fixture = ""
    if split.cells:
        first = split.cells[0]
        fixture = (f'<geom name="fixture" type="box" pos="{_f([*first.fixture_xy, 0.004])}" size="0.006 0.004 0.004" '
                   f'rgba="{_f(first.fixture_rgba)}" contype="0" conaffinity="0"/>')
    lx, ly, lz = split.light_dir
    ld = split.light_diffuse
    br = split.board_rgba
    nl = "\n        "

    return f"""<mujoco model="prefflow_insertion_{spec.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP:.9g}" gravity="0 0 0" integrator="implicitfast" cone="pyramidal"
          iterations="50" ls_iterations="20"/>
  <size memory="2M"/>
  <visual>
    <global offwidth="{max(w, 64)}" offheight="{max(h, 64)}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <map znear="0.005" zfar="20"/>
  </visual>
  <asset>
    <material name="board" rgba="{_f(br)}" specular="0.1"/>
    <material name="bottom" rgba="0.05 0.05 0.06 1"/>
    <material name="bezel" rgba="0.95 0.85 0.20 1"/>
    <material name="peg" rgba="{_f(spec.peg_rgba)}" specular="0.3"/>
    <material name="housing" rgba="{_f(spec.housing_rgba)}"/>
    <material name="table" rgba="0.35 0.27 0.20 1"/>
    <material name="arm" rgba="0.55 0.57 0.60 1"/>
  </asset>
  <worldbody>
    <light name="key" directional="true" dir="{lx:.6g} {ly:.6g} {lz:.6g}" diffuse="{ld:.6g} {ld:.6g} {ld:.6g}"
           specular="0.1 0.1 0.1" castshadow="false"/>
    <geom name="table" type="box" pos="0 0 -0.04" size="0.3 0.3 0.01" material="table" contype="0" conaffinity="0"/>
    {fixture}
    <camera name="front" pos="{_f(fpos)}" xyaxes="{look_at_xyaxes(fpos, ftarget)}" fovy="{ffov}"/>
    <camera name="side" pos="{_f(spos)}" xyaxes="{look_at_xyaxes(spos, starget)}" fovy="{sfov}"/>
    <body name="board" mocap="true" pos="0 0 0">
        {nl.join(board)}
    </body>
    <body name="ee" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" range="{WORKSPACE_LO[0] - 0.01} {WORKSPACE_HI[0] + 0.01}"/>
      <joint name="y" type="slide" axis="0 1 0" range="{WORKSPACE_LO[1] - 0.01} {WORKSPACE_HI[1] + 0.01}"/>
      <joint name="z" type="slide" axis="0 0 1" range="{WORKSPACE_LO[2] - 0.01} {WORKSPACE_HI[2] + 0.01}"/>
      <joint name="yaw" type="hinge" axis="0 0 1" limited="false"/>
      <inertial pos="0 0 {flange_z:.6g}" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="flange" type="cylinder" pos="0 0 {flange_z:.6g}" size="0.012 0.02" material="arm"
            contype="0" conaffinity="0"/>
      <geom name="cam_mount" type="box" pos="0 -0.035 {flange_z:.6g}" size="0.004 0.025 0.003" material="arm"
            contype="0" conaffinity="0"/>
      <camera name="wrist" pos="{_f(wpos)}" xyaxes="{look_at_xyaxes(wpos, wtarget)}" fovy="{wfov}"/>
      <body name="peg" pos="0 0 0">
        <inertial pos="0 0 {peg_len / 2:.6g}" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>
        {nl.join(peg)}
        <site name="ft" pos="0 0 {peg_len + HOUSING_HEIGHT:.6g}" size="0.002"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="ax" joint="x" kp="2000" kv="60" forcerange="-20 20"/>
    <position name="ay" joint="y" kp="2000" kv="60" forcerange="-20 20"/>
    <position name="az" joint="z" kp="2000" kv="60" forcerange="-30 30"/>
    <position name="ayaw" joint="yaw" kp="5" kv="0.14" forcerange="-1 1"/>
  </actuator>
  <sensor>
    <force name="wrist_force" site="ft"/>
  </sensor>
</mujoco>
"""


def yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
