"""Every command README.md and docs/ give names a script, module, grid and flags that exist (issue 32).

A static check, no command runs: each `benchmarks/<x>.py` / `python -m benchmarks.<x>` reference names a file in
benchmarks/ (or its paragraph says the script is "since-removed", for a number measured with a script that a
later commit replaced); each flag of such a command is one its script (or benchmarks/common.py) declares; each
`configs/....json`, `python -m lerobot_prefflow.<module>`, `python <path>.py` and `prefflow-<name>` command exists.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "lerobot_prefflow" / "sim" / "README.md"]

BENCH_FILE = re.compile(r"(?<![\w/])benchmarks/(\w+)\.py\b")
BENCH_MODULE = re.compile(r"python3?\s+-m\s+benchmarks\.(\w+)")
BENCH_CD = re.compile(r"cd benchmarks\s*&&\s*(?:\w+=\S+\s+)*python3?\s+(\w+)\.py\b")
BENCH_COMMAND = re.compile(
    r"python3?\s+(?:-m\s+benchmarks\.(\w+)|benchmarks/(\w+)\.py)|cd benchmarks\s*&&\s*python3?\s+(\w+)\.py"
)
GRID = re.compile(r"(?<![\w/])(configs/[\w/.-]+\.json)")
PKG_MODULE = re.compile(r"python3?\s+-m\s+(lerobot_prefflow(?:\.\w+)+)")
REPO_SCRIPT = re.compile(r"python3?\s+((?:lerobot_prefflow|scripts|tools)/[\w/]+\.py)")  # benchmarks/: above
CONSOLE = re.compile(r"^\s*(?:\$\s+)?(?:[A-Z_]+=\S+\s+)*(prefflow-[a-z]+)\b")
FLAG = re.compile(r"(?<![\w-])(--[A-Za-z][\w.\-]*)")
REMOVED = "since-removed"


def _paragraphs(path: Path):
    """(paragraph text, its lines with shell continuations joined) for each blank-line-separated block."""
    for para in re.split(r"\n\s*\n", path.read_text(encoding="utf-8")):
        yield para, re.sub(r"\\\n\s*", " ", para).splitlines()


def _doc_id(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_benchmark_scripts_exist(doc):
    missing = []
    for para, _ in _paragraphs(doc):
        for rx in (BENCH_FILE, BENCH_MODULE, BENCH_CD):
            for m in rx.finditer(para):
                name = m.group(1)
                if not (ROOT / "benchmarks" / f"{name}.py").is_file() and REMOVED not in para:
                    missing.append(f"benchmarks/{name}.py: {para.strip().splitlines()[0][:100]}")
    assert not missing, (
        f"{_doc_id(doc)} names benchmark scripts that do not exist (point it to the replacement, or say "
        f"'{REMOVED}' with the commit): {missing}"
    )


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_benchmark_command_flags_exist(doc):
    common = (ROOT / "benchmarks" / "common.py").read_text(encoding="utf-8")
    unknown = []
    for _, lines in _paragraphs(doc):
        for line in lines:
            for m in BENCH_COMMAND.finditer(line):
                script = ROOT / "benchmarks" / f"{next(g for g in m.groups() if g)}.py"
                if not script.is_file():
                    continue  # a since-removed script: test_benchmark_scripts_exist
                source = script.read_text(encoding="utf-8") + common
                # the command's own words: up to a comment, the end of the inline code, a pipe or the next command
                words = re.split(r"\s#|`|\||;|&&", line[m.end():])[0]
                for flag in FLAG.findall(words):
                    if flag != "--help" and f'"{flag}"' not in source and f"'{flag}'" not in source:
                        unknown.append(f"{script.name} {flag}")
    assert not unknown, f"{_doc_id(doc)} passes flags its benchmark script does not declare: {unknown}"


@pytest.mark.parametrize("doc", DOCS, ids=_doc_id)
def test_configs_modules_and_commands_exist(doc):
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]
    missing = []
    in_code = False
    for line in doc.read_text(encoding="utf-8").splitlines():
        if line.lstrip().startswith("```"):
            in_code = not in_code
            continue
        for path in GRID.findall(line):
            if "<" not in path and not (ROOT / path).is_file():
                missing.append(path)
        for module in PKG_MODULE.findall(line):
            rel = Path(*module.split("."))
            if not ((ROOT / rel).with_suffix(".py").is_file() or (ROOT / rel / "__main__.py").is_file()):
                missing.append(f"python -m {module}")
        for path in REPO_SCRIPT.findall(line):
            if not (ROOT / path).is_file():
                missing.append(path)
        if in_code and (m := CONSOLE.match(line)) and m.group(1) not in scripts:
            missing.append(m.group(1))
    assert not missing, f"{_doc_id(doc)} names what does not exist: {missing}"


def test_the_scan_sees_the_commands():
    """The patterns match the docs' real commands (a broken pattern would pass every test above vacuously)."""
    text = "\n".join(d.read_text(encoding="utf-8") for d in DOCS)
    assert len(BENCH_MODULE.findall(text)) >= 20
    assert len(BENCH_FILE.findall(text)) >= 20
    assert BENCH_CD.search(text)
    assert len(GRID.findall(text)) >= 20
    assert PKG_MODULE.search(text)
    assert REPO_SCRIPT.search(text)
