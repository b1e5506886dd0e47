#!/usr/bin/env bash
# Install Linea and everything it needs on a Debian (or Ubuntu) machine, then stop.
#
#   packaging/setup.sh          system libraries for Qt's xcb plugin, a virtual environment in .venv,
#                               and Linea with its GUI and benchmark extras
#   packaging/setup.sh --test   the same, plus the test tools, Xvfb and Debian's COLMAP 3.8
#                               (the export must stay readable by it)
#   ... --latest                the newest releases that pyproject.toml allows, instead of the
#                               versions in packaging/constraints.txt that the suite last passed on
#
# Safe to run again: it installs only what is missing. Uses sudo for apt when not root.
set -euo pipefail
cd "$(dirname "$0")/.."

test_mode=0
constraints=(-c packaging/constraints.txt)
for arg in "$@"; do
  case "$arg" in
    --test) test_mode=1 ;;
    --latest) constraints=(--upgrade --upgrade-strategy eager) ;;
    *) echo "setup: unknown option $arg (use --test, --latest)" >&2; exit 2 ;;
  esac
done

pkgs=(python3-venv python3-pip libxcb-cursor0 libxcb-icccm4 libxcb-keysyms1 libxcb-image0
      libxcb-render-util0 libxcb-xinerama0 libxcb-randr0 libxcb-shape0 libxcb-xfixes0 libxcb-xinput0
      libxkbcommon-x11-0 libegl1 libgl1 libdbus-1-3 libfontconfig1 libglib2.0-0)
[ "$test_mode" = 1 ] && pkgs+=(xvfb xauth colmap)

missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -gt 0 ]; then
  sudo=""
  [ "$(id -u)" -ne 0 ] && sudo="sudo"
  echo "setup: installing Debian packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

python="${PYTHON:-python3}"
"$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "setup: Linea needs Python 3.11 or newer" >&2; exit 1; }
[ -x .venv/bin/python ] || "$python" -m venv .venv
extras="gui,bench"
[ "$test_mode" = 1 ] && extras="gui,bench,test"
.venv/bin/python -m pip install -q --disable-pip-version-check "${constraints[@]}" -e ".[$extras]"
echo "setup: done (.venv/bin/linea)"
