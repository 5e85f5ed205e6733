"""``PrefFlowInsertionEnv``: a MuJoCo precision-insertion gymnasium env (one connector task per instance).

The cell's controller is registered to its port detector (a fixed camera's estimate of the port pose,
:class:`~lerobot_prefflow.sim.tasks.SplitSpec`): actions and the tip state are expressed in the detector's port
frame (:func:`~lerobot_prefflow.sim.tasks.world_to_frame`), so "tip at the frame origin, yaw 0" is where the
detector says the seated pose is, and a biased detector moves every policy's targets with it.

Observation: ``{"pixels": {"wrist", "front", "side"}: (H, W, 3) uint8, "agent_pos": (7,) float32}`` where
``agent_pos = [tip x, y, z, yaw, tip vx, vy, vz]`` (``tasks.STATE_NAMES``): tip pose and velocity in the detector
frame (metres, rad, m/s), exactly the simulated robot's observation (sim v4). The wrist force (the contact load
carried by the wrist, fz > 0 when pressing down) is privileged: ``state()["wrist_force"]``, not observed. The estimate itself is not in the state: in this frame it only identifies the episode, and a small
base trained on 50 demos memorised episodes by it instead of reading its own pose (docs/results.md §2c).
Action: ``[x, y, z, yaw]``, an absolute target for the peg tip in the detector frame. The env limits the change
per step to ``MAX_STEP_POS`` (x, y) / ``MAX_STEP_Z`` / ``MAX_STEP_YAW`` relative to the previous target and clips to
the workspace (world frame). ``info`` (reset and every step): ``is_success``, ``insertion_depth`` (m the tip is
below the board top), ``lateral_err`` (m, tip to the true port centre), ``yaw_err`` (rad, wrapped by the
connector's symmetry), and ``misalignment`` (m, see :func:`lerobot_prefflow.sim.tasks.misalignment`).
Success = seated (depth >= port depth - 1.5 mm) while aligned within the clearance (+0.15 mm slack);
the episode terminates on success. A jammed peg sits at depth <= 0 and so never counts.
"""

from __future__ import annotations

import math
import os

from lerobot_prefflow.extras import headless_rendering  # noqa: E402

headless_rendering()  # before mujoco is imported
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from gymnasium import spaces  # noqa: E402

from lerobot_prefflow.extras import require_extra  # noqa: E402
from lerobot_prefflow.sim import scene  # noqa: E402
from lerobot_prefflow.sim.tasks import (  # noqa: E402
    STATE_NAMES,
    frame_to_world,
    get_split,
    get_task,
    misalignment,
    rotate_into_frame,
    world_to_frame,
    wrap_angle,
)

mujoco = require_extra("mujoco", "sim", "The simulated insertion env")

MAX_STEP_POS = 0.01  # m per control step in x and y (0.3 m/s)
MAX_STEP_Z = 0.002  # m per control step in z (6 cm/s). Faster descents let the soft contact "capture" a peg
#                     that overlaps the port rim by less than one substep's travel; at 2 mm/step an offset above
#                     ~1.1-1.2 x clearance jams (1 cm/step: ~1.7 x), so the clearance stays the precision knob.
MAX_STEP_YAW = 0.1  # rad per control step
SUCCESS_ALIGN_SLACK = 0.00015  # m beyond the clearance still counted as aligned (contact compliance)


def _make_renderer(model, height: int, width: int):
    """A ``mujoco.Renderer``; if EGL cannot start, retry once with OSMesa (needs libosmesa6)."""
    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as egl_error:  # noqa: BLE001 - any GL start-up failure
        if os.environ.get("MUJOCO_GL") != "egl":
            raise
        try:
            os.environ["MUJOCO_GL"] = "osmesa"
            os.environ["PYOPENGL_PLATFORM"] = "osmesa"
            return mujoco.Renderer(model, height=height, width=width)
        except Exception as osmesa_error:  # noqa: BLE001
            raise RuntimeError(
                f"could not start headless rendering with EGL ({egl_error}) or OSMesa ({osmesa_error}). Install "
                "libegl1 libegl-mesa0 libgl1-mesa-dri (or libosmesa6) and set MUJOCO_GL=egl (or osmesa)."
            ) from osmesa_error


class PrefFlowInsertionEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": scene.CONTROL_HZ}

    def __init__(
        self,
        task: str = "usb",
        split: str = "demo",
        image_size: int | tuple[int, int] = 64,
        cameras: tuple[str, ...] | list[str] = scene.CAMERAS,
        render_mode: str | None = "rgb_array",
        observation_type: str = "pixels_agent_pos",
        cell: str | None = None,
    ):
        super().__init__()
        self.spec_task = get_task(task)
        self.split_spec = get_split(split)
        if cell is not None:
            self.split_spec.get_cell(cell)  # raises, listing the valid cells
        self.fixed_cell = cell  # None: a multi-cell split draws the cell per episode
        self.cell: str | None = None  # this episode's cell (multi-cell splits only)
        if isinstance(image_size, int):
            image_size = (image_size, image_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        unknown = set(cameras) - set(scene.CAMERAS)
        if unknown:
            raise ValueError(f"unknown cameras {sorted(unknown)}; choose from {scene.CAMERAS}")
        if observation_type not in ("pixels_agent_pos", "agent_pos"):
            raise ValueError("observation_type must be 'pixels_agent_pos' or 'agent_pos'")
        self.cameras = tuple(cameras)
        self.observation_type = observation_type
        self.render_mode = render_mode
        self.task_name = task
        self.split = split
        self.task = self.spec_task.description
        self.task_description = self.spec_task.description

        self.model = mujoco.MjModel.from_xml_string(scene.build_mjcf(self.spec_task, self.split_spec, self.image_size))
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        self._board_mocap = self.model.body("board").mocapid[0]
        self._ft_site = self.model.site("ft").id
        self._board_mat = self.model.material("board").id
        self._fixture_geom = self.model.geom("fixture").id if self.split_spec.cells else None
        self._force_adr = self.model.sensor("wrist_force").adr[0]
        self._ctrl_lo = scene.WORKSPACE_LO.copy()
        self._ctrl_hi = scene.WORKSPACE_HI.copy()
        self.port_pose = np.zeros(3)  # x, y, yaw of the port in the world
        self.port_estimate = np.zeros(3)  # what the cell's port detector reports (in the state)
        self._target = np.zeros(4)
        self.elapsed_steps = 0

        h, w = self.image_size
        obs_spaces = {
            "agent_pos": spaces.Box(-np.inf, np.inf, shape=(len(STATE_NAMES),), dtype=np.float32),
        }
        if observation_type == "pixels_agent_pos":
            obs_spaces["pixels"] = spaces.Dict(
                {c: spaces.Box(0, 255, shape=(h, w, 3), dtype=np.uint8) for c in self.cameras}
            )
        self.observation_space = spaces.Dict(obs_spaces)
        # Targets are relative to the detected port (z is not); the world workspace clip applies after the frame change.
        lo, hi = [-0.1, -0.1, self._ctrl_lo[2], -1.3], [0.1, 0.1, self._ctrl_hi[2], 1.3]
        self.action_space = spaces.Box(low=np.float32(lo), high=np.float32(hi), dtype=np.float32)

    # ------------------------------------------------------------------ state
    @property
    def tip_pos(self) -> np.ndarray:
        return self.data.qpos[:3].copy()

    @property
    def tip_yaw(self) -> float:
        return float(self.data.qpos[3])

    @property
    def target(self) -> np.ndarray:
        """The target the actuators currently track (after rate limiting and clipping), as an action: in the
        detector frame. ``world_target`` is the same target in the world."""
        return world_to_frame(self._target, self.port_estimate)

    @property
    def world_target(self) -> np.ndarray:
        return self._target.copy()

    def to_action(self, world_pose) -> np.ndarray:
        """The action that targets ``world_pose = [x, y, z, yaw]`` (world frame) in this episode."""
        return world_to_frame(world_pose, self.port_estimate)

    def true_port_in_frame(self) -> np.ndarray:
        """The true seated pose ``[x, y, 0, yaw]`` as an action in the detector frame (privileged): what a policy
        aiming at the frame's origin, as a demo-trained one does, is off by."""
        pose = world_to_frame([self.port_pose[0], self.port_pose[1], 0.0, self.port_pose[2]], self.port_estimate)
        pose[2] = 0.0
        return pose

    def wrist_force(self) -> np.ndarray:
        """Contact load on the wrist in the world frame (fz > 0 when pressing down on the board)."""
        f_site = self.data.sensordata[self._force_adr : self._force_adr + 3]
        rot = self.data.site_xmat[self._ft_site].reshape(3, 3)
        return -(rot @ f_site)

    def port_errors(self) -> dict[str, float]:
        """Geometric errors of the peg with respect to the port (privileged)."""
        spec = self.spec_task
        ex, ey, _, yaw = world_to_frame(self.data.qpos[:4], self.port_pose)  # the true port's frame
        yaw_err = wrap_angle(yaw, spec.symmetry)
        depth = -float(self.data.qpos[2])  # board top is z = 0
        return {
            "ex": float(ex),
            "ey": float(ey),
            "lateral_err": float(math.hypot(ex, ey)),
            "yaw_err": float(yaw_err),
            "insertion_depth": depth,
            "misalignment": float(misalignment(spec, ex, ey, yaw_err)),
        }

    def privileged_state(self) -> dict:
        """Everything the scripted expert and the takeover gate may read."""
        err = self.port_errors()
        return {
            **err,
            "tip_pos": self.tip_pos,
            "tip_yaw": self.tip_yaw,
            "tip_vel": self.data.qvel[:3].copy(),
            "wrist_force": self.wrist_force(),
            "port_pose": self.port_pose.copy(),
            "port_estimate": self.port_estimate.copy(),
            "target": self.target,  # detector frame, like actions
            "cell": self.cell,
            "is_success": self._is_success(err),
        }

    def _is_success(self, err: dict | None = None) -> bool:
        err = err or self.port_errors()
        spec = self.spec_task
        seated = err["insertion_depth"] >= spec.depth - spec.seat_tolerance
        aligned = err["misalignment"] <= spec.clearance + SUCCESS_ALIGN_SLACK
        return bool(seated and aligned)

    def _info(self) -> dict:
        err = self.port_errors()
        return {
            "is_success": self._is_success(err),
            "insertion_depth": err["insertion_depth"],
            "lateral_err": err["lateral_err"],
            "yaw_err": err["yaw_err"],
            "misalignment": err["misalignment"],
        }

    # ------------------------------------------------------------- rendering
    def _ensure_renderer(self):
        if self._renderer is None:
            h, w = self.image_size
            self._renderer = _make_renderer(self.model, h, w)
        return self._renderer

    def render_camera(self, camera: str) -> np.ndarray:
        renderer = self._ensure_renderer()
        renderer.update_scene(self.data, camera=camera)
        return renderer.render()

    def render(self):
        """One HWC uint8 frame from the front camera."""
        return self.render_camera("front")

    def _obs(self) -> dict:
        frame = self.port_estimate
        vel = rotate_into_frame(self.data.qvel[:3], frame)
        state = np.concatenate([self.to_action(self.data.qpos[:4]), vel]).astype(np.float32)
        obs = {"agent_pos": state}
        if self.observation_type == "pixels_agent_pos":
            obs["pixels"] = {c: self.render_camera(c) for c in self.cameras}
        return obs

    # ------------------------------------------------------------------- gym
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random
        sp = self.split_spec
        mujoco.mj_resetData(self.model, self.data)
        r = sp.port_xy_range
        self.port_pose = np.array([rng.uniform(-r, r), rng.uniform(-r, r), rng.uniform(-1, 1) * sp.port_yaw_range])
        self.data.mocap_pos[self._board_mocap] = [self.port_pose[0], self.port_pose[1], 0.0]
        self.data.mocap_quat[self._board_mocap] = scene.yaw_quat(self.port_pose[2])
        s = sp.start_xy_range
        start = np.array(
            [
                self.port_pose[0] + rng.uniform(-s, s),
                self.port_pose[1] + rng.uniform(-s, s),
                rng.uniform(*sp.start_z_range),
                self.port_pose[2] + rng.uniform(-1, 1) * sp.start_yaw_range,
            ]
        )
        # Drawn after the start pose so that port and start poses are the same for a seed with or without it.
        noise_xy, noise_yaw = sp.port_estimate_noise
        error = rng.normal(size=3) * np.array([noise_xy, noise_xy, noise_yaw])
        cell = self._choose_cell(rng, options, seed)
        self.port_estimate = self.port_pose + sp.bias_for(self.spec_task.name, cell) + error
        if options and "start" in options:  # explicit world start pose (tests, takeovers from chosen states)
            start = np.asarray(options["start"], dtype=float)
        start = np.clip(start, self._ctrl_lo, self._ctrl_hi)
        self.data.qpos[:4] = start
        self.data.ctrl[:4] = start
        self._target = start.copy()
        self.elapsed_steps = 0
        mujoco.mj_forward(self.model, self.data)
        return self._obs(), self._info()

    def _choose_cell(self, rng, options: dict | None, seed: int | None) -> str | None:
        """This episode's cell (multi-cell splits): ``options["cell"]``, the env's fixed cell, else the seed's,
        ``seed % cells`` (consecutive seeds cycle through the cells, so any run of seeds is balanced), or a draw
        after every other one when there is no seed. A seed's poses and detector noise never depend on the cell.
        Sets the cell's colours."""
        cells = self.split_spec.cells
        chosen = (options or {}).get("cell") or self.fixed_cell
        if not cells:
            if chosen is not None:
                self.split_spec.get_cell(chosen)  # raises: this split has no cells
            return None
        if chosen is not None:
            spec = self.split_spec.get_cell(chosen)
        else:
            spec = cells[seed % len(cells) if seed is not None else int(rng.integers(len(cells)))]
        self.model.mat_rgba[self._board_mat] = spec.board_rgba
        self.model.geom_rgba[self._fixture_geom] = spec.fixture_rgba
        self.cell = spec.name
        return spec.name

    def step(self, action):
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.shape != (4,):
            raise ValueError(f"action must have 4 values [x, y, z, yaw], got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            action = self.target
        action = frame_to_world(action, self.port_estimate)
        lim = np.array([MAX_STEP_POS, MAX_STEP_POS, MAX_STEP_Z, MAX_STEP_YAW])
        target = np.clip(action, self._target - lim, self._target + lim)
        target = np.clip(target, self._ctrl_lo, self._ctrl_hi)
        self._target = target
        self.data.ctrl[:4] = target
        mujoco.mj_step(self.model, self.data, nstep=scene.SUBSTEPS)
        self.elapsed_steps += 1
        info = self._info()
        terminated = info["is_success"]
        reward = 1.0 if terminated else 0.0
        return self._obs(), reward, terminated, False, info

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
