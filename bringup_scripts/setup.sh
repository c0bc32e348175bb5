#!/usr/bin/env bash
# Creates .venv (a ROS 2 Jazzy prefix built from PyPI wheels), repairs the wheels'
# exported CMake include paths, and colcon-builds every package into install/.
# Idempotent: dependencies are reinstalled only when requirements.txt or
# constraints.txt change, and colcon rebuilds only what changed.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
venv="$root/.venv"
python_bin="${WAYVLA_PYTHON:-python3.11}"

fail() { echo "make setup: ERROR: $*" >&2; exit 1; }
step() { echo "make setup: $*"; }

command -v "$python_bin" >/dev/null || fail "$python_bin not found; install CPython 3.11 (the ROS 2 Jazzy wheels are cp311)."
command -v cmake >/dev/null || fail "cmake not found; install it (apt-get install cmake) to build wayvla_msgs."
command -v cc >/dev/null || command -v gcc >/dev/null || fail "no C compiler found; install gcc/g++ (apt-get install build-essential)."
command -v c++ >/dev/null || command -v g++ >/dev/null || fail "no C++ compiler found; install g++."
free_kb=$(df -Pk "$root" | awk 'NR==2 {print $4}')
[ "${free_kb:-0}" -gt 4000000 ] || [ -f "$venv/.wayvla-deps" ] || fail "less than 4 GB free on $(df -P "$root" | awk 'NR==2{print $6}'); the environment needs about 3 GB."

if [ ! -x "$venv/bin/python" ]; then
  step "creating $venv"
  "$python_bin" -m venv "$venv" || fail "could not create the virtual environment"
fi
# colcon must not crawl into the venv (it holds setup.py files of its own).
touch "$venv/COLCON_IGNORE"

deps_hash=$(cat requirements.txt constraints.txt | sha256sum | cut -d' ' -f1)
mkdir -p log
if [ "$(cat "$venv/.wayvla-deps" 2>/dev/null)" != "$deps_hash" ]; then
  step "installing pinned dependencies (requirements.txt, constraints.txt)"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt > log/pip-install.txt 2>&1 \
    || { grep -v "^WARNING: Location" log/pip-install.txt | tail -30 >&2; fail "pip install failed (is the package registry reachable? full log: log/pip-install.txt)"; }
  # Known defect of the ros-jazzy wheels: exported CMake files name the wheel
  # builder's Python (/opt/python/cp311-cp311/...). Point them at this interpreter.
  py_inc=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  np_inc=$("$venv/bin/python" -c 'import numpy; print(numpy.get_include())')
  step "repairing exported CMake include paths -> $py_inc, $np_inc"
  { grep -rlF "/opt/python/cp311-cp311" "$venv/share" --include='*.cmake' || true; } | while read -r f; do
    sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#$py_inc#g" \
           -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#$np_inc#g" "$f"
  done
  if grep -rqF "/opt/python/cp311-cp311" "$venv/share" --include='*.cmake'; then
    fail "some exported CMake files still name /opt/python/cp311-cp311"
  fi
  echo "$deps_hash" > "$venv/.wayvla-deps"
else
  step "dependencies up to date"
fi

export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
export PATH="$venv/bin:$PATH"
packages=(wayvla_msgs wayvla_core wayvla_sim wayvla_eval wayvla_ros wayvla_planner_node wayvla_executor_node wayvla_sim_bridge wayvla_telemetry wayvla_bringup)
step "colcon build (${packages[*]})"
"$venv/bin/colcon" --log-base log build --symlink-install --base-paths "${packages[@]}" \
  --event-handlers console_cohesion- summary- status- \
  --cmake-args -DPython3_EXECUTABLE="$venv/bin/python" -DBUILD_TESTING=OFF -Wno-dev \
  > log/colcon-build.txt 2>&1 || { tail -50 log/colcon-build.txt >&2; fail "colcon build failed (full log: log/colcon-build.txt)"; }
step "done: source bringup_scripts/env.sh to use the workspace"
