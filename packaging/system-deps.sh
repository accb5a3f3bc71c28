#!/usr/bin/env bash
# Debian packages the tool needs: Qt's runtime libraries (even offscreen), fonts so text does
# not render as boxes, poppler-utils (pdftoppm: PDF floor plans, the report's page check) and
# python3-venv for the virtual environment.
# Usage: system-deps.sh            install what is missing (as root), else print the command
set -u
PKGS="libgl1 libegl1 libxkbcommon0 libfontconfig1 libdbus-1-3 libglib2.0-0 fonts-dejavu-core \
libxcb-cursor0 libxkbcommon-x11-0 libxcb-icccm4 libxcb-keysyms1 libxcb-shape0 \
poppler-utils"
# python3-venv only where the interpreter cannot make a virtual environment by itself
"${PYTHON:-python3}" -c "import ensurepip, venv" 2>/dev/null || PKGS="$PKGS python3-venv"

if ! command -v dpkg-query >/dev/null 2>&1; then
    echo "system-deps: not a Debian system; make sure Qt 6's runtime libraries and a font are installed."
    exit 0
fi
missing=""
for p in $PKGS; do
    status=$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)
    case "$status" in
        *"install ok installed"*) ;;
        *) missing="$missing $p" ;;
    esac
done
[ -z "$missing" ] && exit 0
if [ "$(id -u)" = "0" ]; then
    echo "system-deps: installing$missing"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq && apt-get install -y -qq --no-install-recommends $missing >/dev/null \
        || echo "system-deps: apt-get failed; install by hand: apt-get install$missing"
else
    echo "system-deps: missing Debian packages. Run:  sudo apt-get install$missing"
fi
exit 0
