#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment and print its path on the last line of stdout.
#
# The venv lives outside the checkout, keyed by a hash of the dependency spec and the interpreter, so CI and
# fresh clones reuse it while the spec is unchanged, and build it from nothing on a new machine (~3 min, ~6 GB:
# LeRobot's torch comes from PyPI as a CUDA build; it runs on the CPU).
#   PREFFLOW_VENV_ROOT   where cached venvs live (default: ~/.cache/lerobot-prefflow)
#   PREFFLOW_PYTHON      a Python >= 3.12 to use instead of searching for one
#   PREFFLOW_EXTRAS      the extras to install, comma-separated (default: sim,bench,test); e.g.
#                        PREFFLOW_EXTRAS=sim,bench,test,metaworld builds a separate venv with Meta-World
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

find_python() {
    if [ -n "${PREFFLOW_PYTHON:-}" ]; then echo "$PREFFLOW_PYTHON"; return; fi
    local candidates=()
    for name in python3.13 python3.12 python3; do
        command -v "$name" >/dev/null 2>&1 && candidates+=("$(command -v "$name")")
    done
    # pyenv shims refuse to run unversioned interpreters, so look at pyenv's installs directly.
    local pyenv_root="${PYENV_ROOT:-$HOME/.pyenv}"
    if command -v pyenv >/dev/null 2>&1; then pyenv_root="$(pyenv root)"; fi
    for p in "$pyenv_root"/versions/3.1[2-9]*/bin/python3 /usr/bin/python3.1[2-9] /usr/local/bin/python3.1[2-9]; do
        [ -x "$p" ] && candidates+=("$p")
    done
    for p in "${candidates[@]}"; do
        if "$p" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; then
            echo "$p"; return
        fi
    done
    echo "error: LeRobot >= 0.5 needs Python >= 3.12 and none was found. Install one (e.g. 'pyenv install 3.12')" \
         "or point PREFFLOW_PYTHON at it." >&2
    exit 1
}

system_packages() {
    # Headless MuJoCo rendering (EGL / OSMesa) and FFmpeg for torchcodec video decoding.
    local missing=()
    for pkg in libegl1 libgl1-mesa-dri libegl-mesa0 libosmesa6 ffmpeg; do
        dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
    done
    if [ "${#missing[@]}" -gt 0 ] && command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        echo "installing system packages: ${missing[*]}" >&2
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}") \
            >"${TMPDIR:-/tmp}/prefflow-apt.log" 2>&1 \
            || echo "warning: could not install ${missing[*]}; rendering or video decoding may fail" >&2
    fi
}

py="$(find_python)"
pyver="$("$py" -c 'import sys; print("%d.%d" % sys.version_info[:2])')"
default_extras="sim,bench,test"
extras="${PREFFLOW_EXTRAS:-$default_extras}"
# Key on the dependency spec only, so editing other parts of pyproject.toml does not rebuild the venv; and only on
# the extras this venv installs (with the extras they name), so adding another extra does not rebuild it.
key="$("$py" - "$here/pyproject.toml" "$extras" <<'PY'
import hashlib, json, sys, tomllib
project = tomllib.load(open(sys.argv[1], "rb"))["project"]
optional = project.get("optional-dependencies", {})
chosen = [e.strip() for e in sys.argv[2].split(",") if e.strip()]
unknown = [e for e in chosen if e not in optional]
if unknown:
    sys.exit(f"error: PREFFLOW_EXTRAS names {', '.join(unknown)}, not extras of this project; "
             f"use some of {', '.join(optional)}")
self_ref = project["name"] + "["
reached, todo = set(), list(chosen)
while todo:  # follow self-references such as "lerobot_policy_prefflow[sim,bench]"
    extra = todo.pop()
    if extra in reached:
        continue
    reached.add(extra)
    for req in optional[extra]:
        if req.startswith(self_ref):
            todo += [e.strip() for e in req[len(self_ref):req.index("]")].split(",")]
# With the default extras this is the whole table as it was before `metaworld` was added: the same key as then.
spec = [project.get("dependencies", []), {e: optional[e] for e in reached}, sys.version_info[:2]]
print(hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12])
PY
)"
root="${PREFFLOW_VENV_ROOT:-$HOME/.cache/lerobot-prefflow}"
if [ "$extras" = "$default_extras" ]; then
    venv="$root/venv-py$pyver-$key"
else  # the extras in the name, so `ls` tells the venvs apart
    venv="$root/venv-py$pyver-${extras//,/-}-$key"
fi

system_packages
mkdir -p "$root"
# One builder at a time: parallel CI jobs or shells wait here instead of racing on the same folder.
exec 9>"$root/.lock-$key"
pip_log="$root/pip-$key.log"
quiet_pip() {  # pip's output (warnings included) goes to a log, shown only if pip fails
    if ! PIP_CONSTRAINT="" "$venv/bin/pip" "$@" >>"$pip_log" 2>&1; then
        echo "error: pip $* failed; its output (from $pip_log):" >&2
        tail -n 40 "$pip_log" >&2
        exit 1
    fi
}
flock 9
: >"$pip_log"  # this run's pip output only
if [ ! -f "$venv/.complete" ]; then
    echo "creating $venv with $py (first time: about 3 minutes)" >&2
    rm -rf "$venv"
    mkdir -p "$root"
    "$py" -m venv "$venv"
    # The machine-wide pip constraint (if any) caps torch for other Pythons; LeRobot pins its own range.
    quiet_pip install -q --upgrade pip
    quiet_pip install -q -e "$here[$extras]"
    touch "$venv/.complete"
else
    # Re-link this checkout (a fresh clone lives in another folder) without touching dependencies.
    quiet_pip install -q --no-deps --no-build-isolation -e "$here"
fi
echo "$venv"
