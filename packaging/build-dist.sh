#!/usr/bin/env bash
# Build the one-folder bundle dist/uwbc/ and the release archive
# dist/uwbc-VERSION-linux-x86_64.tar.gz (bundle, desktop entry, icon, installer script).
# Run from the project root through `make dist` (which installs the pinned PyInstaller).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
version=$("$PYTHON" -c 'import tomllib; print(tomllib.load(open("pyproject.toml","rb"))["project"]["version"])')
arch=$(uname -m)
rm -rf dist/uwbc build/pyinstaller
"$PYTHON" -m PyInstaller --noconfirm --clean --log-level WARN \
    --distpath dist --workpath build/pyinstaller packaging/uwbc.spec
test -x dist/uwbc/uwbc
# The interpreter library of a self-built Python carries ~15 MB of debug symbols.
if command -v strip >/dev/null; then
    find dist/uwbc/_internal -maxdepth 1 -name 'libpython3*.so*' -type f -exec strip --strip-debug {} +
fi
# What must never ship: the developer's venv paths, tests, caches.
if find dist/uwbc \( -name '__pycache__' -o -name '*.pyc' -path '*/tests/*' -o -name 'conftest.py' \) | grep -q .; then
    echo "build-dist: test files or caches found in the bundle" >&2; exit 1
fi
name="uwbc-$version-linux-$arch"
stage="build/release/$name"
rm -rf "build/release"
mkdir -p "$stage"
cp -a dist/uwbc "$stage/uwbc"
install -m 644 packaging/uwbc.desktop "$stage/uwbc.desktop"
install -m 644 resources/icons/uwbc.png "$stage/uwbc.png"
install -m 644 resources/icons/uwbc.svg "$stage/uwbc.svg"
install -m 755 packaging/install-linux.sh "$stage/install-linux.sh"
mkdir -p "$stage/resources"
cp -a resources/sites "$stage/resources/sites"
install -m 644 packaging/INSTALL.txt "$stage/INSTALL.txt"
tar -C build/release -czf "dist/$name.tar.gz" "$name"
size=$(du -sm dist/uwbc | cut -f1)
echo "bundle dist/uwbc: ${size} MB (limit 300 MB); archive dist/$name.tar.gz: $(du -sm "dist/$name.tar.gz" | cut -f1) MB"
if [ "$size" -gt 300 ]; then echo "build-dist: the bundle is over 300 MB" >&2; exit 1; fi
