"""Sim v4's multi-cell splits: cells the cameras tell apart, each with its own detector bias at deploy."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_prefflow.sim.env import PrefFlowInsertionEnv
from lerobot_prefflow.sim.tasks import SPLIT_SPECS, SPLITS, TASKS, get_split


def _cell_of(env, seed: int) -> str:
    env.reset(seed=seed)
    return env.cell


def test_unknown_split_and_cell_names_list_the_valid_ones():
    from lerobot_prefflow.sim.configuration import PrefFlowInsertionEnvConfig

    with pytest.raises(ValueError, match="deploy_cells"):
        get_split("deploy_v4")
    with pytest.raises(ValueError, match="demo, deploy, demo_cells, deploy_cells"):
        PrefFlowInsertionEnvConfig(task="usb", split="nope")
    with pytest.raises(ValueError, match="amber, teal, violet, olive"):
        PrefFlowInsertionEnvConfig(task="usb", split="deploy_cells", cell="red")
    with pytest.raises(ValueError, match="amber, teal, violet, olive"):
        PrefFlowInsertionEnv(task="usb", split="deploy_cells", cell="red", observation_type="agent_pos")
    with pytest.raises(ValueError, match="single cell.*demo_cells, deploy_cells"):
        PrefFlowInsertionEnv(task="usb", split="deploy", cell="amber", observation_type="agent_pos")
    env = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    with pytest.raises(ValueError, match="single cell"):
        env.reset(seed=0, options={"cell": "amber"})
    cfg = PrefFlowInsertionEnvConfig(task="usb", split="deploy_cells", cell="teal")
    assert cfg.gym_kwargs["cell"] == "teal"
    assert "cell" not in PrefFlowInsertionEnvConfig(task="usb", split="deploy").gym_kwargs


def test_single_cell_splits_are_unchanged():
    """The committed splits keep their settings and draws (every cached result stays reproducible)."""
    assert SPLITS[:2] == ("demo", "deploy")
    for name in ("demo", "deploy"):
        assert SPLIT_SPECS[name].cells == ()
    env = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    env.reset(seed=300_000)
    assert env.cell is None and env.privileged_state()["cell"] is None
    assert "fixture" not in [env.model.geom(i).name for i in range(env.model.ngeom)]


@pytest.mark.parametrize("task", TASKS)
def test_cell_biases_cancel_on_average_and_differ_in_direction(task):
    split = get_split("deploy_cells")
    biases = np.array([split.bias_for(task, c) for c in split.cell_names])
    assert len(biases) == 4
    assert np.allclose(biases.mean(0), 0.0, atol=1e-12)  # one constant offset corrects no cell on average
    signs = {tuple(np.sign(b[:2])) for b in biases}
    assert len(signs) == 4  # every cell needs a correction along another diagonal
    assert np.all(np.abs(biases[:, :2]) >= 0.5 * split.port_estimate_noise[0])
    demo = get_split("demo_cells")
    assert demo.cell_names == split.cell_names
    assert all(np.allclose(demo.bias_for(task, c), 0.0) for c in demo.cell_names)


def test_a_seed_gives_the_same_poses_and_noise_on_deploy_and_deploy_cells():
    """The cell is drawn after every other draw, so a seed's poses and detector noise are the deploy split's."""
    deploy = PrefFlowInsertionEnv(task="usb", split="deploy", observation_type="agent_pos")
    cells = PrefFlowInsertionEnv(task="usb", split="deploy_cells", observation_type="agent_pos")
    split = cells.split_spec
    drawn = []
    for seed in range(300_000, 300_040):
        deploy.reset(seed=seed)
        cells.reset(seed=seed)
        assert np.array_equal(deploy.port_pose, cells.port_pose)
        assert np.array_equal(deploy.tip_pos, cells.tip_pos)
        noise = deploy.port_estimate - deploy.port_pose - deploy.split_spec.bias_for("usb")
        assert np.allclose(cells.port_estimate - cells.port_pose, noise + split.bias_for("usb", cells.cell))
        drawn.append(cells.cell)
        cells.reset(seed=seed, options={"cell": "violet"})  # a chosen cell changes only the cell
        assert cells.cell == "violet" and np.array_equal(deploy.port_pose, cells.port_pose)
        assert np.allclose(cells.port_estimate - cells.port_pose, noise + split.bias_for("usb", "violet"))
    assert set(drawn) == set(split.cell_names)


def test_cameras_tell_the_cells_apart_and_the_cell_is_drawn_per_episode():
    env = PrefFlowInsertionEnv(task="usb", split="deploy_cells", image_size=32)
    means = {}
    for cell in env.split_spec.cell_names:
        obs, _ = env.reset(seed=5, options={"cell": cell})
        means[cell] = np.concatenate([obs["pixels"][c].reshape(-1, 3).mean(0) for c in ("wrist", "front", "side")])
    env.close()
    names = list(means)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.abs(means[a] - means[b]).max() > 3.0, (a, b)  # mean colour differs by > 3 of 255 somewhere
    fixed = PrefFlowInsertionEnv(task="usb", split="deploy_cells", cell="olive", observation_type="agent_pos")
    assert {_cell_of(fixed, s) for s in range(10)} == {"olive"}
    free = PrefFlowInsertionEnv(task="usb", split="deploy_cells", observation_type="agent_pos")
    counts = {c: 0 for c in free.split_spec.cell_names}
    for s in range(200_000, 200_200):
        free.reset(seed=s)
        counts[free.cell] += 1
    assert set(counts.values()) == {50}  # consecutive seeds cycle through the cells
    assert [_cell_of(free, s) for s in (8, 9, 10, 11)] == list(free.split_spec.cell_names)
    free.reset()  # no seed: drawn, still one of the cells
    assert free.cell in free.split_spec.cell_names
