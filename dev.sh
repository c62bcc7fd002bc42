#!/usr/bin/env bash
# One entry point for a fresh clone: creates .venv (if needed), installs the project into it, then
#   ./dev.sh run [carform run options]   runs the main job (paper's saturated marching scenario)
#   ./dev.sh test [pytest options]       lint + test suite (what CI runs)
# Nothing needs activating by hand; re-running only reinstalls when pyproject.toml changed.
set -euo pipefail
cd "$(dirname "$0")"

pick_python() {
  for py in "${PYTHON:-}" python3.11 python3 python; do
    [ -n "$py" ] || continue
    if command -v "$py" >/dev/null 2>&1 &&
       "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
      echo "$py"; return 0
    fi
  done
  echo "dev.sh: need Python >= 3.11 (set PYTHON=/path/to/python3.11)" >&2
  return 1
}

# Headless rendering (MuJoCo's Renderer with MUJOCO_GL=egl, falling back to osmesa) needs Mesa's
# EGL or OSMesa libraries, which a stock Debian/Ubuntu lacks (docs/rendering.md).
GL_PACKAGES="libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6"

ensure_gl() {
  if ldconfig -p 2>/dev/null | grep -q "libEGL_mesa.so.0" && ldconfig -p 2>/dev/null | grep -q "libOpenGL.so.0"; then
    return 0
  fi
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "dev.sh: installing the headless GL libraries: $GL_PACKAGES" >&2
    # Not fatal: without GL everything but the videos works, and the render tests say why they skip.
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
        apt-get install -y -qq --no-install-recommends $GL_PACKAGES; } >&2 ||
      echo "dev.sh: could not install $GL_PACKAGES; videos will fail until they are installed" >&2
  else
    echo "dev.sh: videos need headless GL; install it with: sudo apt-get install $GL_PACKAGES" >&2
  fi
}

setup() {
  local py stamp want
  if [ ! -x .venv/bin/python ]; then
    py=$(pick_python)
    echo "dev.sh: creating .venv with $py" >&2
    "$py" -m venv .venv
  fi
  stamp=.venv/.carform-installed
  want=$(cat pyproject.toml dev.sh | sha256sum | cut -d' ' -f1)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "dev.sh: installing carform-mj and its dependencies into .venv" >&2
    # --no-compile: byte-compiling every dependency is half the install; imports compile what they load
    .venv/bin/python -m pip install --quiet --no-compile -e '.[test,gym,cluster,warp]'
    echo "$want" > "$stamp"
  fi
}

cmd=${1:-run}
[ $# -gt 0 ] && shift
case "$cmd" in
  setup) setup; ensure_gl ;;
  run)   setup; ensure_gl; exec .venv/bin/carform run paper_marching_saturated --backend physics "$@" ;;
  test)  setup; ensure_gl
         .venv/bin/ruff check .
         # One worker per core (pytest-xdist), the warp tests together on one of them (one compile of
         # their kernels); pass -n 0 to run in this process.
         exec .venv/bin/python -m pytest -n auto --dist loadgroup "$@" ;;
  *) echo "usage: ./dev.sh [setup|run|test] [options]" >&2; exit 2 ;;
esac
