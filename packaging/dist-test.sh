#!/usr/bin/env bash
# make dist-test: smoke test of the release archive built by make dist (packaging/dist_test.py).
set -euo pipefail
cd "$(dirname "$0")/.."
exec "${PYTHON:-.venv/bin/python}" packaging/dist_test.py "$@"
