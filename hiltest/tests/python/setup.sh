#!/bin/sh
# Makes the Python environment of the hiltest tests: target/py-venv-hiltest with the pinned
# packages of hiltest/tests/python/requirements.txt, and a stamp of the requirements it was
# made from (the tests use it as it is when the stamp matches). Run by .ci/run, and by the
# tests themselves on first use when CI is not set.
set -eu
here="$(cd "$(dirname "$0")" && pwd)"
venv="$here/../../../target/py-venv-hiltest"
req="$here/requirements.txt"
if [ -f "$venv/requirements.stamp" ] && cmp -s "$req" "$venv/requirements.stamp"; then
    exit 0
fi
python3 -m venv "$venv"
"$venv/bin/pip" install -q --disable-pip-version-check -r "$req"
cp "$req" "$venv/requirements.stamp"
