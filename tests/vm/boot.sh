#!/usr/bin/env bash
# Boot the vcan VM: kernel + initramfs, console on stdout, no network, TCG only
# (nested KVM hangs on the CI machines, so /dev/kvm is never used).
#
# usage: boot.sh --kernel VMLINUZ --initrd INITRD [--timeout SECONDS]
#                [--mem MB] [--smp N] [--machine TYPE]
# Without --timeout this execs qemu, so the caller's child pid is qemu itself
# (tests/src/vm.rs relies on that to kill it on its own timeout).
set -euo pipefail
die() { echo "vm/boot: ERROR: $*" >&2; exit 1; }
# pc, not microvm: microvm boots ~1 s faster but has no HPET/ACPI PM timer, and
# on a loaded host the guest then hangs calibrating the TSC ("tsc: Unable to
# calibrate against PIT"). GANTRY_VM_MACHINE overrides.
machine=${GANTRY_VM_MACHINE:-pc}
kernel= initrd= timeout= mem=${GANTRY_VM_MEM:-1024} smp=${GANTRY_VM_SMP:-2}
while (($#)); do
    case $1 in
        --kernel) kernel=$2; shift 2 ;;
        --initrd) initrd=$2; shift 2 ;;
        --timeout) timeout=$2; shift 2 ;;
        --mem) mem=$2; shift 2 ;;
        --smp) smp=$2; shift 2 ;;
        --machine) machine=$2; shift 2 ;;
        *) die "unknown argument $1" ;;
    esac
done
[[ -f $kernel ]] || die "--kernel FILE required (got '$kernel')"
[[ -f $initrd ]] || die "--initrd FILE required (got '$initrd')"
command -v qemu-system-x86_64 >/dev/null || die "qemu-system-x86_64 not found; run tests/vm/prepare.sh or: apt-get install -y --no-install-recommends qemu-system-x86"
cmd=(qemu-system-x86_64 -accel tcg -cpu max -m "$mem" -smp "$smp" -machine "$machine"
     -nodefaults -no-user-config -display none -monitor none -serial stdio
     -no-reboot -kernel "$kernel" -initrd "$initrd"
     -append "console=ttyS0 quiet loglevel=3 panic=-1 oops=panic")
if [[ -n $timeout ]]; then
    exec timeout -k 5 "$timeout" "${cmd[@]}" </dev/null
fi
exec "${cmd[@]}" </dev/null
