#!/usr/bin/env bash
# Per-user installation of uwbc on Linux, from the unpacked release archive
# (uwbc-VERSION-linux-x86_64/): no root, no Python needed.
#
#   ./install-linux.sh              install or upgrade into ~/.local
#   ./install-linux.sh --prefix DIR install under DIR instead of ~/.local
#   ./install-linux.sh --uninstall  remove the program (never the calibration database)
#
# The program goes to PREFIX/lib/uwbc/, the command to PREFIX/bin/uwbc, the menu entry and icon
# to the XDG data folders. The user's calibration database is not in any of these: it lives in
# ~/.local/share/uwbc/calibration.db (platformdirs), so an upgrade or an uninstall keeps it.
# From a source checkout (no bundle beside this script) only the menu entry is installed, for
# a `uwbc` command already on PATH (pip install).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
prefix="$HOME/.local"
action=install
while [ $# -gt 0 ]; do
    case "$1" in
        --prefix) prefix=${2:?--prefix needs a folder}; shift 2 ;;
        --uninstall) action=uninstall; shift ;;
        -h|--help) sed -n '2,14p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "install-linux.sh: unknown option '$1' (see --help)" >&2; exit 2 ;;
    esac
done
data="${XDG_DATA_HOME:-$HOME/.local/share}"
apps="$data/applications"
icons="$data/icons/hicolor/256x256/apps"
libdir="$prefix/lib/uwbc"
bindir="$prefix/bin"

if [ "$action" = uninstall ]; then
    rm -rf "$libdir" "$libdir.new" "$libdir.old"
    rm -f "$bindir/uwbc" "$apps/uwbc.desktop" "$icons/uwbc.png"
    echo "uwbc removed; the calibration database in $data/uwbc/ was kept"
    exit 0
fi

desktop="$here/uwbc.desktop"; [ -f "$desktop" ] || desktop="$here/../packaging/uwbc.desktop"
icon="$here/uwbc.png"; [ -f "$icon" ] || icon="$here/../resources/icons/uwbc.png"
mkdir -p "$apps" "$icons"
install -m 644 "$icon" "$icons/uwbc.png"

if [ -x "$here/uwbc/uwbc" ]; then
    mkdir -p "$prefix/lib" "$bindir"
    # Copy beside the old version, then swap: an interrupted upgrade leaves the old one working.
    rm -rf "$libdir.new" "$libdir.old"
    cp -a "$here/uwbc" "$libdir.new"
    [ -d "$libdir" ] && mv "$libdir" "$libdir.old"
    mv "$libdir.new" "$libdir"
    rm -rf "$libdir.old"
    ln -sfn "$libdir/uwbc" "$bindir/uwbc"
    exe="$libdir/uwbc"
    version=$("$exe" --version 2>/dev/null || echo "uwbc (version unknown)")
else
    exe=$(command -v uwbc || true)
    [ -n "$exe" ] || { echo "install-linux.sh: no bundle beside this script and no uwbc on PATH" >&2; exit 2; }
    version="menu entry for $exe"
fi
sed "s|^Exec=uwbc |Exec=$exe |" "$desktop" > "$apps/uwbc.desktop"
chmod 644 "$apps/uwbc.desktop"
command -v update-desktop-database >/dev/null && update-desktop-database -q "$apps" 2>/dev/null || true
echo "installed $version"
echo "  command:    $bindir/uwbc"
echo "  menu entry: $apps/uwbc.desktop"
case ":$PATH:" in *":$bindir:"*) ;; *) echo "  note: $bindir is not on PATH; add it, or start $exe" ;; esac
