#!/usr/bin/env bash
# Run one executable inside the vcan VM (manual / CI debugging entry point;
# the Rust harness in tests/src/vm.rs does the same with several commands).
#
# usage: run-in-vm.sh [--timeout SECONDS] [--file VMPATH=HOSTPATH]... [--tree VMDIR=HOSTDIR]...
#                     [--exclude PATTERN]... [--vcan LIST] [--keep DIR] -- EXECUTABLE [ARGS...]
# Exit status: the executable's exit code inside the VM; 125 when the VM
# failed (setup error, no sentinel, timeout).
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
timeout=300 vcan="vcan0,vcan1" keep=
extra=()
while (($#)); do
    case $1 in
        --timeout) timeout=$2; shift 2 ;;
        --file) extra+=(--file "$2"); shift 2 ;;
        --tree) extra+=(--tree "$2"); shift 2 ;;
        --exclude) extra+=(--exclude "$2"); shift 2 ;;
        --vcan) vcan=$2; shift 2 ;;
        --keep) keep=$2; shift 2 ;;
        --) shift; break ;;
        *) break ;;
    esac
done
(($#)) || { echo "usage: $0 [options] -- EXECUTABLE [ARGS...]" >&2; exit 2; }
exe=$(realpath "$1"); shift
name=$(basename "$exe")

eval "$("$here/prepare.sh")"
export VM_MODULES VM_BUSYBOX
work=${keep:-$(mktemp -d "${TMPDIR:-/tmp}/gantry-vm.XXXXXX")}
mkdir -p "$work"
[[ -n $keep ]] || trap 'rm -rf "$work"' EXIT

q() { printf "'%s'" "${1//\'/\'\\\'\'}"; }
{
    echo "echo 'VCAN-TEST-BEGIN $name'"
    printf '( cd /tmp && exec %s' "$(q "/opt/gantry/bin/$name")"
    for a in "$@"; do printf ' %s' "$(q "$a")"; done
    echo ' ) </dev/null'
    echo "echo \"VCAN-TEST-EXIT $name \$?\""
} > "$work/commands.sh"

"$here/build-initramfs.sh" --out "$work/initrd.cpio" --commands "$work/commands.sh" \
    --vcan "$vcan" --file "/opt/gantry/bin/$name=$exe" "${extra[@]}"
start=$(date +%s.%N)
set +e
"$here/boot.sh" --kernel "$VM_KERNEL" --initrd "$work/initrd.cpio" --timeout "$timeout" | tr -d '\r' | tee "$work/console.log"
qrc=${PIPESTATUS[0]}
set -e
echo "vm/run-in-vm: VM ran $(echo "$(date +%s.%N) - $start" | bc 2>/dev/null || echo '?') s (qemu status $qrc)" >&2
rc=$(sed -n "s/^.*VCAN-TEST-EXIT $name \([0-9]*\).*$/\1/p" "$work/console.log" | tail -1)
if [[ -z $rc ]]; then
    echo "vm/run-in-vm: ERROR: no 'VCAN-TEST-EXIT $name' line in the console (qemu status $qrc)" >&2
    exit 125
fi
exit "$rc"
