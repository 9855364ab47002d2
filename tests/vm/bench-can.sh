#!/usr/bin/env bash
# Run `hil bench can ARGS` inside the vcan VM, for kernels without CAN, and print its
# output (the table, or the JSON with --json).
#
# usage: tests/vm/bench-can.sh [ARGS...]     ARGS as for `hil bench can`, e.g.
#        tests/vm/bench-can.sh --nodes 2 --cycles 2000
# Builds `hil` (release) first. Everything in the VM is emulated (qemu TCG), so the
# absolute figures are slow; compare the rows of one run with each other.
# Exit status: the benchmark's; 125 when the VM failed.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)

cargo build --release --quiet --manifest-path "$root/Cargo.toml" -p hil --bin hil
target=${CARGO_TARGET_DIR:-$root/target}
hil=$(realpath "$target/release/hil")

work=$(mktemp -d "${TMPDIR:-/tmp}/gantry-bench-can.XXXXXX")
trap 'rm -rf "$work"' EXIT
set +e
"$here/run-in-vm.sh" --timeout 1800 --keep "$work/vm" -- "$hil" bench can "$@" \
    >"$work/console.txt" 2>"$work/stderr.txt"
rc=$?
set -e
if [[ $rc == 125 ]]; then
    cat "$work/stderr.txt" "$work/console.txt" >&2
    exit "$rc"
fi
# What the benchmark printed: between the harness's markers, without kernel messages.
sed -n '/VCAN-TEST-BEGIN hil$/,/VCAN-TEST-EXIT hil /p' "$work/vm/console.log" |
    sed '1d;$d' | grep -v '^\[ *[0-9]*\.[0-9]*\] ' || true
exit "$rc"
