#!/usr/bin/env bash
# Set up offirl-bench from nothing: a virtual environment in .venv with the suite installed (editable) and its test tools.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e ".[test,ray]"
