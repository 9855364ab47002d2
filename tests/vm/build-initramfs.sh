#!/usr/bin/env bash
# Build the initramfs of the vcan VM.
#
# usage: build-initramfs.sh --out FILE --commands FILE [--file VMPATH=HOSTPATH]...
#                           [--tree VMDIR=HOSTDIR]... [--exclude PATTERN]...
#                           [--vcan vcan0,vcan1] [--gzip]
#
#   --commands FILE   sh fragment sourced by /init (see tests/src/vm.rs for the
#                     generated form); each command prints VCAN-TEST-EXIT lines
#   --file V=H        put host file H at VM path V (absolute); dynamically linked
#                     executables also get every library `ldd` lists, at the
#                     same path, plus the dynamic loader
#                     (ELF files are copied with `objcopy --strip-debug` when
#                     objcopy exists, unless GANTRY_VM_NO_STRIP=1)
#   --tree V=H        put the contents of host directory H at VM directory V, as
#                     they are (symlinks kept, modification times preserved, so
#                     .pyc files stay valid; ELF files not stripped); every shared
#                     library an ELF file in it needs is added as for --file
#   --exclude P       leave out of every --tree what matches P (tar --exclude:
#                     a name or glob, matched at any depth)
#   --vcan LIST       vcan interfaces /init creates (default vcan0,vcan1)
#   --gzip            gzip -1 the archive (default: uncompressed, which boots
#                     faster under TCG and builds faster)
#
# Needs VM_MODULES and VM_BUSYBOX from prepare.sh; runs prepare.sh itself when
# they are not in the environment.
set -euo pipefail
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
die() { echo "vm/build-initramfs: ERROR: $*" >&2; exit 1; }

out= commands= vcan="vcan0,vcan1" gz=0
files=() trees=() excludes=()
while (($#)); do
    case $1 in
        --out) out=$2; shift 2 ;;
        --commands) commands=$2; shift 2 ;;
        --file) files+=("$2"); shift 2 ;;
        --tree) trees+=("$2"); shift 2 ;;
        --exclude) excludes+=(--exclude="$2"); shift 2 ;;
        --vcan) vcan=$2; shift 2 ;;
        --gzip) gz=1; shift ;;
        *) die "unknown argument $1" ;;
    esac
done
[[ -n $out ]] || die "--out is required"
[[ -n $commands && -f $commands ]] || die "--commands FILE is required and must exist"

if [[ -z ${VM_MODULES:-} || -z ${VM_BUSYBOX:-} ]]; then
    eval "$("$here/prepare.sh")"
fi

stage=$(mktemp -d "${TMPDIR:-/tmp}/gantry-vm-root.XXXXXX")
trap 'rm -rf "$stage"' EXIT
mkdir -p "$stage"/{bin,sbin,usr/bin,usr/sbin,etc,proc,sys,dev,tmp,run,root,gantry,lib/modules/gantry}
cp "$VM_BUSYBOX" "$stage/bin/busybox"
cp "$here/init" "$stage/init"
chmod 755 "$stage/init"
# Device nodes the kernel needs before devtmpfs is mounted.
mknod -m 600 "$stage/dev/console" c 5 1 2>/dev/null || true
mknod -m 666 "$stage/dev/null" c 1 3 2>/dev/null || true

: > "$stage/gantry/modules"
for m in can can-raw can-bcm can-dev vcan; do
    [[ -f "$VM_MODULES/$m.ko" ]] || die "missing $VM_MODULES/$m.ko (rerun prepare.sh)"
    cp "$VM_MODULES/$m.ko" "$stage/lib/modules/gantry/"
    echo "$m" >> "$stage/gantry/modules"
done
tr ',' '\n' <<<"$vcan" | grep -v '^$' > "$stage/gantry/vcan-ifaces" || true
cp "$commands" "$stage/gantry/commands.sh"

cat > "$stage/etc/passwd" <<'P'
root:x:0:0:root:/root:/bin/sh
nobody:x:65534:65534:nobody:/nonexistent:/bin/false
P
cat > "$stage/etc/group" <<'G'
root:x:0:
nogroup:x:65534:
G
echo "127.0.0.1 localhost gantry-vm" > "$stage/etc/hosts"

declare -A seen=()
add_libs() { # copy the shared libraries of ELF $1 (and the loader)
    local f=$1 line lib
    ldd "$f" >/dev/null 2>&1 || return 0   # static or not an ELF executable
    while read -r line; do
        case $line in
            *"not found"*) die "$f: shared library not found: $line" ;;
            *"=> /"*) lib=${line#*=> }; lib=${lib%% (*} ;;
            /*) lib=${line%% (*} ;;
            *) continue ;;
        esac
        [[ -n ${seen[$lib]:-} ]] && continue
        seen[$lib]=1
        mkdir -p "$stage$(dirname "$lib")"
        cp -L "$lib" "$stage$lib"
    done < <(ldd "$f")
}

for spec in "${files[@]}"; do
    vm=${spec%%=*} host=${spec#*=}
    [[ $vm == /* ]] || die "VM path must be absolute: $spec"
    case $vm in /proc/*|/sys/*|/dev/*|/run/*) die "$vm would be hidden by a mount in the VM" ;; esac
    [[ -e $host ]] || die "host file does not exist: $host (for $vm)"
    mkdir -p "$stage$(dirname "$vm")"
    cp -L "$host" "$stage$vm"
    # Debug builds are mostly DWARF (vcan-suite: 15 MB -> 0.8 MB); drop it but
    # keep the symbol table so panics still name functions.
    if [[ ${GANTRY_VM_NO_STRIP:-} != 1 && $(head -c 4 "$host" | od -An -tx1 | tr -d ' ') == 7f454c46 ]] \
        && command -v objcopy >/dev/null; then
        objcopy --strip-debug "$stage$vm" 2>/dev/null || cp -L "$host" "$stage$vm"
    fi
    if [[ -x $host ]]; then add_libs "$host"; fi
done

for spec in "${trees[@]}"; do
    vm=${spec%%=*} host=${spec#*=}
    [[ $vm == /* ]] || die "VM path must be absolute: $spec"
    case $vm in /proc*|/sys*|/dev*|/run*) die "$vm would be hidden by a mount in the VM" ;; esac
    [[ -d $host ]] || die "host directory does not exist: $host (for $vm)"
    mkdir -p "$stage$vm"
    tar -C "$host" "${excludes[@]}" -cf - . | tar -C "$stage$vm" -xpf - \
        || die "copying $host to $vm failed"
    while IFS= read -r -d '' f; do
        if [[ $(head -c 4 "$f" | od -An -tx1 | tr -d ' ') == 7f454c46 ]]; then add_libs "$f"; fi
    done < <(find "$stage$vm" -type f \( -name '*.so' -o -name '*.so.*' -o -perm -u+x \) -print0)
done

mkdir -p "$(dirname "$out")"
tmp_out="$out.tmp.$$"
if [[ $gz == 1 ]]; then
    (cd "$stage" && find . -print0 | cpio --null -o -H newc -R 0:0 --quiet | gzip -1) > "$tmp_out"
else
    (cd "$stage" && find . -print0 | cpio --null -o -H newc -R 0:0 --quiet) > "$tmp_out"
fi
mv "$tmp_out" "$out"
echo "vm/build-initramfs: wrote $out ($(du -h "$out" | cut -f1))" >&2
