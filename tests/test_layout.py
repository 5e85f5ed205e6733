"""The package's shape: small modules, imports that point one way, a plugin that installs without the simulator,
and a wheel that carries its cards and configs."""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lerobot_prefflow"
MAX_LINES = 500


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """Every project module `name` imports, at module level or inside functions (both run, sooner or later)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
                base = f"{base}.{node.module}" if node.module else base
            else:
                base = node.module or ""
            # `from pkg import mod` imports the module `pkg.mod`; `from mod import name` imports `mod`.
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        found |= {t for t in targets if t in known and t != name}
    return found


def import_cycles() -> list[list[str]]:
    """Strongly connected components of more than one module in the import graph (Tarjan)."""
    mods = modules()
    graph = {name: imports_of(name, path, set(mods)) for name, path in mods.items()}
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return cycles


def test_every_module_is_at_most_500_lines():
    long = {str(p.relative_to(PACKAGE)): n for p in PACKAGE.rglob("*.py")
            if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


def test_imports_point_one_way():
    assert import_cycles() == []


# Layers, lowest first: a module imports only from its own layer or below (the package's __init__, which
# registers everything with LeRobot, is exempt). Table IV's controls live in `experiments` (controls.py,
# label_flips.py): the policy holds only what a user sets.
LAYERS = [
    {"atomic", "extras", "package_data", "quiet", "losses", "guidance_schedule", "guidance_config", "unfinalized"},
    {"backbones", "metrics", "scoring", "scorer", "feature_cache", "inversion"},
    {"base", "guidance"},
    {"data", "hub", "tuning"},
    {"policies"},
    {"sim", "metaworld", "rollout"},
    {"experiments"},
    {"scripts"},
]


def layer_of(name: str) -> int:
    group = name.split(".")[1]
    return next(i for i, layer in enumerate(LAYERS) if group in layer)


def test_imports_run_down_the_layers():
    mods = modules()
    upward = sorted(f"{name} -> {target}" for name, path in mods.items() if name != "lerobot_prefflow"
                    for target in imports_of(name, path, set(mods)) if target != "lerobot_prefflow"
                    and layer_of(target) > layer_of(name))
    assert upward == []
    assert {g for layer in LAYERS for g in layer} >= {n.split(".")[1] for n in mods if n != "lerobot_prefflow"}


# A function-local import defers a cost: right for a heavy or optional dependency that a light module must not pull
# in when it is imported (LeRobot's plugin discovery imports every config; `--help` stays fast), pointless for the
# standard library or for a project module that is light itself. `pty` exists on POSIX only.
HEAVY = {"torch", "lerobot", "transformers", "mujoco", "matplotlib", "huggingface_hub", "pyarrow", "pandas", "av",
         "datasets", "gymnasium", "PIL", "cv2", "tokenizers", "safetensors", "accelerate"}
LOCAL_ALLOWED = {"pty"}


def _targets(node, package: str, known: set[str]) -> list[str]:
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    base = node.module or ""
    if node.level:
        base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
        base = f"{base}.{node.module}" if node.module else base
    return [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]


def heavy_modules() -> set[str]:
    """Project modules whose import, at module level and through their packages, loads a `HEAVY` dependency."""
    mods = modules()
    known = set(mods)
    direct: dict[str, set[str]] = {}
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        tree = ast.parse(path.read_text())
        scopes = [n for n in tree.body if not isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)]
        found = {t for n in scopes for node in ast.walk(n) if isinstance(node, ast.Import | ast.ImportFrom)
                 for t in _targets(node, package, known)}
        parents = {".".join(name.split(".")[:i]) for i in range(2, len(name.split(".")))}
        direct[name] = (found | parents) - {name}
    heavy = {n for n, found in direct.items() if {t.split(".")[0] for t in found} & HEAVY}
    while True:
        more = {n for n, found in direct.items() if n not in heavy and found & heavy}
        if not more:
            return heavy
        heavy |= more


def test_function_local_imports_are_for_heavy_dependencies_only():
    mods, heavy = modules(), heavy_modules()
    known, stdlib = set(mods), set(sys.stdlib_module_names)
    needless = []
    for name, path in mods.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        for fn in ast.walk(ast.parse(path.read_text())):
            if not isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            for node in ast.walk(fn):
                if isinstance(node, ast.Import | ast.ImportFrom):
                    for target in _targets(node, package, known):
                        top = target.split(".")[0]
                        light_project = target in known and target not in heavy and target != "lerobot_prefflow"
                        if top not in LOCAL_ALLOWED and (top in stdlib or top == "numpy" or light_project):
                            needless.append(f"{path.relative_to(PACKAGE.parent)}:{node.lineno} {target}")
    assert needless == []


def test_the_checker_sees_function_local_imports(tmp_path):
    mods = {"lerobot_prefflow.a", "lerobot_prefflow.b"}
    (tmp_path / "a.py").write_text("def f():\n    from .b import g\n")
    assert imports_of("lerobot_prefflow.a", tmp_path / "a.py", mods) == {"lerobot_prefflow.b"}


@pytest.mark.parametrize("module", ["lerobot_prefflow.guidance", "lerobot_prefflow.scoring"])
def test_guidance_depends_on_protocols_not_on_the_concrete_scorer_or_base(module):
    mods = modules()
    assert {"lerobot_prefflow.scorer", "lerobot_prefflow.backbones.pi05"}.isdisjoint(
        imports_of(module, mods[module], set(mods)))


def test_the_policy_plugin_runs_without_the_simulator_or_plots(base_dir, tmp_path):
    """What a robot user installs: LeRobot's discovery import, a prefflow policy on its base, its processors and
    `prefflow-pairs --help`, with MuJoCo and matplotlib unimportable."""
    script = f"""
import sys
for blocked in ("mujoco", "matplotlib"):
    sys.modules[blocked] = None  # `import mujoco` now raises ImportError
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.import_utils import register_third_party_plugins
register_third_party_plugins()
from lerobot_prefflow.policies.prefflow.configuration_prefflow import PrefflowConfig
from lerobot_prefflow.policies.prefflow.modeling_prefflow import PrefflowPolicy
from lerobot_prefflow.policies.prefflow.processor_prefflow import make_prefflow_pre_post_processors
config = PrefflowConfig(base_path={str(base_dir)!r}, device="cpu", push_to_hub=False,
                        output_features={{"action": PolicyFeature(FeatureType.ACTION, (4,))}})
policy = PrefflowPolicy(config)
make_prefflow_pre_post_processors(config)
from lerobot_prefflow.scripts import prefflow_pairs
try:
    prefflow_pairs.parse_args(["--help"])
except SystemExit:
    pass
print("scorer parameters:", sum(p.numel() for p in policy.scorer.parameters()))
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "scorer parameters:" in proc.stdout and "--takeovers.repo_id" in proc.stdout


def test_the_simulator_without_mujoco_says_which_extra_to_install():
    script = """
import sys
sys.modules["mujoco"] = None
from lerobot_prefflow.sim import make_env
make_env("usb")
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "pip install 'lerobot_policy_prefflow[sim]'" in proc.stderr


# Issue 32 moved the rollout harness out of `sim` into `rollout`, and the LeRobot robot and teleoperator into
# `sim/lerobot_robot`. The old modules stay, as re-exports only, so that scripts and configs naming them keep working.
OLD_PATHS = {
    "takeovers": "CORRECTION_EXPERT_PARAMS GateConfig TakeoverGate EpisodeStats Policy run_takeover_episode summarize "
                 "BiasedScriptedPolicy LeRobotPolicyAdapter cli_overrides env_config_for record_takeovers evaluate "
                 "evaluate_expert",
    "evaluation": "run_episode_wave evaluate_batched",
    "recording": "CAMERAS INTERVENTION_KEY dataset_features obs_to_frame default_repo_id atomic_dataset make_env "
                 "record_demos tile save_video expert_video",
    "config_robot": "ROBOT_TYPE DEFAULT_SIM_ID SIM_CAMERAS PrefflowSimRobotConfig",
    "config_teleop": "TELEOP_TYPE PrefflowScriptedTeleopConfig",
    "robot": "ACTION_KEYS STATE_KEYS EpisodeResults PrefflowSimRobot seed_policy_noise",
    "teleop": "PrefflowScriptedTeleop",
    "link": "HUMAN_FILE KEYBOARD_FILE JsonlTail JsonlWriter read_all",
    "session": "SessionObserver SessionTally EpisodeState SimSession get_session release_session",
    "human": "MODES ENGAGED_ALIGN_SLACK ScriptedHuman",
    "keyboard_driver": "check_command drive main",
}


@pytest.mark.parametrize("old", sorted(OLD_PATHS))
def test_the_old_sim_paths_re_export_the_moved_names(old):
    import importlib

    module = importlib.import_module(f"lerobot_prefflow.sim.{old}")
    tree = ast.parse((PACKAGE / "sim" / f"{old}.py").read_text())
    assert not [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.ClassDef)]  # nothing defined here
    for name in OLD_PATHS[old].split():
        value = getattr(module, name)
        if isinstance(value, type) or callable(value) and hasattr(value, "__code__"):  # the new module's very object
            home = value.__module__
            assert home.startswith(("lerobot_prefflow.rollout.", "lerobot_prefflow.sim.lerobot_robot.")) or (
                home == "lerobot_prefflow.sim"), (name, home)
            assert getattr(importlib.import_module(home), name) is value


def test_the_old_keyboard_driver_file_still_runs_without_importing_the_package():
    path = str(PACKAGE / "sim" / "keyboard_driver.py")
    script = f"""
import runpy, sys
sys.path.insert(0, {str(PACKAGE / "sim")!r})  # as `python {path}` sets it
sys.argv = [{path!r}]
try:
    runpy.run_path({path!r}, run_name="__main__")
except SystemExit as stop:
    print(stop.code)  # no `--`: the driver's usage
print("package imported:", "lerobot_prefflow" in sys.modules)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "The scripted human's fingers and ears" in proc.stdout and "package imported: False" in proc.stdout


def test_the_wheel_carries_cards_configs_shipped_bases_and_entry_points(tmp_path):
    root = PACKAGE.parent
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                           "-w", str(tmp_path), str(root)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (wheel,) = tmp_path.glob("lerobot_policy_prefflow-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {p.relative_to(root).as_posix() for folder in ("hub_cards", "configs", "shipped_bases")
               for p in (PACKAGE / folder).rglob("*") if p.is_file()}
    assert shipped and shipped <= names
    assert {f"lerobot_prefflow/shipped_bases/usb/{name}" for name in ("provenance.json", "model.safetensors")} <= names
    assert "lerobot_prefflow/py.typed" in names and "lerobot_policy_prefflow/__init__.py" in names
    (entry_points,) = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry_points).decode()
    for script in ("prefflow-pairs", "prefflow-push", "prefflow-sim", "prefflow-bench", "prefflow-tune"):
        assert f"{script} = lerobot_prefflow.scripts." in text
