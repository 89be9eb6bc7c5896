#!/usr/bin/env bash
# One entry point for a fresh machine (run as root, or with the system packages present):
#   bash setup.sh demo [photoimpostor demo options]   install everything, run the demo
#   bash setup.sh test [pytest options]               install everything, run the tests
# Re-running is fast: system packages and the venv are only touched when missing/stale.
set -euo pipefail
cd "$(dirname "$0")"

die() { echo "setup.sh: $*" >&2; exit 1; }

mode=${1:-}
[ $# -gt 0 ] && shift
case "$mode" in demo|test) ;; *) die "usage: bash setup.sh demo|test [args...]";; esac

# --- system libraries: Open3D needs libusb; headless GL needs Mesa's EGL + llvmpipe; the viewer's
#     window needs GLX; the tests open that window under Xvfb ---
missing=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }
have_lib 'libusb-1.0.so.0' || missing+=(libusb-1.0-0)
have_lib 'libgomp.so.1' || missing+=(libgomp1)
have_lib 'libEGL.so.1' || missing+=(libegl1)
have_lib 'libEGL_mesa.so.0' || missing+=(libegl-mesa0)
compgen -G '/usr/lib/*/dri/swrast_dri.so' >/dev/null || missing+=(libgl1-mesa-dri)
have_lib 'libGL.so.1' || missing+=(libgl1)
have_lib 'libGLX_mesa.so.0' || missing+=(libglx-mesa0)
# the web export vendors three.js and the tests run the Khronos glTF validator: both from npm
command -v npm >/dev/null || missing+=(nodejs npm)
if [ "$mode" = test ]; then
  command -v Xvfb >/dev/null || missing+=(xvfb)
  command -v xauth >/dev/null || missing+=(xauth)
  command -v chromium >/dev/null || missing+=(chromium)  # the web export's browser test
fi
if [ ${#missing[@]} -gt 0 ]; then
  [ "$(id -u)" -eq 0 ] || die "missing system packages: ${missing[*]} (run as root, or apt-get install them)"
  echo "setup.sh: installing system packages: ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# --- Python environment ---
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || die "$PY is older than Python 3.10"
[ -x .venv/bin/python ] || "$PY" -m venv .venv
stamp=.venv/.photoimpostor-installed
want=$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "setup.sh: installing Python packages into .venv (first run: a few minutes)"
  log=.venv/pip-install.log
  if ! .venv/bin/python -m pip install -c constraints.txt -e '.[test]' >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    die "pip install failed (full log: $log)"
  fi
  echo "$want" > "$stamp"
fi

# --- JavaScript the exports vendor (viewer/web/package-lock.json), fetched here, never at run time ---
web=viewer/web
want_js=$(sha256sum "$web/package-lock.json" | cut -d' ' -f1)
if [ "$(cat "$web/node_modules/.photoimpostor-installed" 2>/dev/null)" != "$want_js" ]; then
  echo "setup.sh: installing the web export's JavaScript into $web/node_modules"
  if ! (cd "$web" && npm ci --no-audit --no-fund >../../.venv/npm-install.log 2>&1); then
    tail -n 30 .venv/npm-install.log >&2
    die "npm ci failed (full log: .venv/npm-install.log)"
  fi
  echo "$want_js" > "$web/node_modules/.photoimpostor-installed"
fi

case "$mode" in
  demo) exec .venv/bin/photoimpostor demo "$@" ;;
  test) exec .venv/bin/python -m pytest "$@" ;;
esac
