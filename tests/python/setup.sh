#!/bin/sh
# Makes a Python environment of the tests: `setup.sh [REQUIREMENTS VENV]` makes the venv
# VENV with the pinned packages of REQUIREMENTS (default: this folder's requirements.txt in
# target/py-venv), and a stamp of the requirements it was made from (the tests use it as it
# is when the stamp matches). Run by .ci/run, and by the tests themselves
# (`tests::python::Env`) on first use when CI is not set.
set -eu
here="$(cd "$(dirname "$0")" && pwd)"
req="${1:-$here/requirements.txt}"
venv="${2:-$here/../../target/py-venv}"
if [ -f "$venv/requirements.stamp" ] && cmp -s "$req" "$venv/requirements.stamp"; then
    exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check -r "$req"
cp "$req" "$venv/requirements.stamp"
