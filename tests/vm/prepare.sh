#!/usr/bin/env bash
# Prepare everything the vcan VM needs; idempotent and fast once cached.
#
#  * host tools: qemu-system-x86_64, a static busybox, cpio, gzip, and what the
#    suite runs against can-bridge: can-utils (cangen, candump, canplayer) and
#    Debian's python3.11 (installed with apt-get unless CI=true or
#    GANTRY_VM_NO_INSTALL=1, in which case a missing tool is an error that
#    names the exact command);
#  * the Python CANopen stack: the wheels pinned in tests/vm/python/requirements.txt
#    (canopen, python-can, ...) are fetched with `pip download` and unpacked and
#    byte-compiled into the cache, for Debian's python3.11 (which goes into the VM);
#  * a Debian kernel with CAN modules: the .deb is fetched with
#    `apt-get download` into the cache and vmlinuz plus can.ko, can-raw.ko,
#    can-bcm.ko, can-dev.ko and vcan.ko are extracted (decompressed if .ko.xz/.ko.zst).
#
# usage: prepare.sh [--tools-only]   (--tools-only: no qemu, busybox or kernel; for
#                                      a host kernel with vcan)
#
# On success prints KEY=VALUE lines on stdout (diagnostics go to stderr):
#   VM_KERNEL=<vmlinuz>  VM_MODULES=<dir with the .ko>  VM_BUSYBOX=<path>
#   VM_KERNEL_PKG=<package>  VM_KERNEL_VERSION=<deb version>
#   VM_PYTHON=<python3.11>  VM_PYTHON_LIB=<its stdlib dir>
#   VM_PYTHON_SITE=<dir with canopen, can, ...>  VM_CAN_UTILS=<dir with cangen, candump, canplayer>
#
# Environment:
#   GANTRY_VM_CACHE       cache dir (default ${XDG_CACHE_HOME:-$HOME/.cache}/gantry-hil-vm)
#   GANTRY_VM_KERNEL_PKG  kernel package (default linux-image-6.1.0-58-amd64,
#                         falling back to what linux-image-amd64 depends on)
#   GANTRY_VM_NO_INSTALL  1: never apt-get install, only report
set -euo pipefail

log() { echo "vm/prepare: $*" >&2; }
die() { echo "vm/prepare: ERROR: $*" >&2; exit 1; }

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE="${GANTRY_VM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gantry-hil-vm}"
PINNED_PKG="linux-image-6.1.0-58-amd64"
# can-bcm: python-can sends periodic frames (canopen's SYNC and heartbeat producers)
# through the kernel's broadcast manager.
MODULES=(can can-raw can-bcm can-dev vcan)
APT_PKGS_MSG="apt-get update && apt-get install -y --no-install-recommends qemu-system-x86 busybox-static cpio gzip xz-utils can-utils python3.11"
REQUIREMENTS="$here/python/requirements.txt"
# Debian's interpreter, not whatever python3 is first in PATH: the VM gets this binary
# with its standard library, and the wheels are fetched for it.
PYTHON=/usr/bin/python3.11
CAN_UTILS=(cangen candump canplayer cansend)

tools_only=0
while (($#)); do
    case $1 in
        --tools-only) tools_only=1; shift ;;
        *) die "unknown argument $1 (usage: prepare.sh [--tools-only])" ;;
    esac
done

no_install=0
if [[ "${CI:-}" == "true" || "${GANTRY_VM_NO_INSTALL:-}" == "1" ]]; then no_install=1; fi

apt_updated=0
apt_update() {
    if [[ $apt_updated == 0 ]]; then
        log "apt-get update"
        apt-get update -qq >&2 || die "apt-get update failed"
        apt_updated=1
    fi
}

static_busybox() {
    local b
    for b in /bin/busybox /usr/bin/busybox; do
        if [[ -x $b ]] && ! ldd "$b" >/dev/null 2>&1; then echo "$b"; return 0; fi
    done
    return 1
}

# A python with pip to download wheels with (any version: the wheels are pinned for 3.11).
pip_python() {
    local p
    for p in python3 "$PYTHON"; do
        if command -v "$p" >/dev/null && "$p" -m pip --version >/dev/null 2>&1; then
            command -v "$p"; return 0
        fi
    done
    return 1
}

# ---- host tools -------------------------------------------------------------
missing=()
if [[ $tools_only == 0 ]]; then
    command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
    static_busybox >/dev/null || missing+=(busybox-static)
    command -v cpio >/dev/null || missing+=(cpio)
    command -v gzip >/dev/null || missing+=(gzip)
    command -v xz >/dev/null || missing+=(xz-utils)
    command -v dpkg-deb >/dev/null || die "dpkg-deb not found: the VM harness needs a Debian-based host"
fi
command -v ldd >/dev/null || missing+=(libc-bin)
for t in "${CAN_UTILS[@]}"; do
    if [[ ! -x /usr/bin/$t ]]; then missing+=(can-utils); break; fi
done
[[ -x $PYTHON && -d /usr/lib/python3.11/lib-dynload ]] || missing+=(python3.11)
pip_python >/dev/null || missing+=(python3-pip)
if ((${#missing[@]})); then
    if [[ $no_install == 1 ]]; then
        die "missing prerequisite package(s): ${missing[*]}. Install with: apt-get update && apt-get install -y --no-install-recommends ${missing[*]} (all the vcan tests use: $APT_PKGS_MSG)"
    fi
    [[ $(id -u) == 0 ]] || die "missing prerequisite package(s): ${missing[*]}; not root, so run: sudo sh -c 'apt-get update && apt-get install -y --no-install-recommends ${missing[*]}'"
    apt_update
    log "apt-get install ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2 \
        || die "apt-get install ${missing[*]} failed"
fi
for t in "${CAN_UTILS[@]}"; do
    [[ -x /usr/bin/$t ]] || die "/usr/bin/$t missing after install (need package can-utils)"
done
PIP_PYTHON=$(pip_python) || die "no python with pip after install (need package python3-pip)"

mkdir -p "$CACHE"
exec 9>"$CACHE/.lock"
flock 9

# ---- the Python CANopen stack ---------------------------------------------------
# Unpacked once per requirements.txt: a wheel is a zip of the files site-packages holds.
# Byte-compiled with unchecked hashes, so the .pyc stay valid whatever the copies' mtimes
# (compiling under TCG at every import would cost seconds).
[[ -f $REQUIREMENTS ]] || die "$REQUIREMENTS not found"
site_key=$( (cat "$REQUIREMENTS"; "$PYTHON" -c 'import sys; print(sys.version)') | sha256sum | cut -c1-16)
SITE="$CACHE/python-site-$site_key"
if [[ ! -f "$SITE/ok" ]]; then
    rm -rf "$SITE"; mkdir -p "$SITE/wheels" "$SITE/site"
    log "pip download (with $PIP_PYTHON) the wheels of $REQUIREMENTS into $SITE"
    pip_cmd=("$PIP_PYTHON" -m pip download --quiet --no-deps --require-hashes --only-binary=:all:
             --python-version 3.11 --implementation cp --abi cp311
             --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64
             --platform manylinux2014_x86_64 --platform manylinux_2_5_x86_64 --platform manylinux1_x86_64
             -r "$REQUIREMENTS" -d "$SITE/wheels")
    "${pip_cmd[@]}" >&2 \
        || die "could not download the Python CANopen stack (needs the PyPI registry): ${pip_cmd[*]}"
    for w in "$SITE"/wheels/*.whl; do
        "$PYTHON" -m zipfile -e "$w" "$SITE/site" || die "cannot unpack $w"
    done
    "$PYTHON" -m compileall -q -j 0 --invalidation-mode unchecked-hash "$SITE/site" >&2 \
        || die "compileall of $SITE/site failed"
    PYTHONPATH="$SITE/site" "$PYTHON" -c 'import canopen, can.interfaces.socketcan' >&2 \
        || die "the unpacked CANopen stack does not import with $PYTHON"
    rm -rf "$SITE/wheels"
    touch "$SITE/ok"
fi
tools_lines() {
    echo "VM_PYTHON=$PYTHON"
    echo "VM_PYTHON_LIB=/usr/lib/python3.11"
    echo "VM_PYTHON_SITE=$SITE/site"
    echo "VM_CAN_UTILS=/usr/bin"
}
if [[ $tools_only == 1 ]]; then
    tools_lines
    exit 0
fi
BUSYBOX=$(static_busybox) || die "no static busybox after install (need package busybox-static)"

# ---- kernel -----------------------------------------------------------------
kernel_candidate() { # prints the candidate version of package $1, empty if none
    apt-cache policy "$1" 2>/dev/null | awk '/Candidate:/ {print $2}' | grep -v '(none)' || true
}

has_modules() { # whether extracted kernel dir $1 is complete, every module included
    local m
    [[ -f "$1/ok" ]] || return 1
    for m in "${MODULES[@]}"; do [[ -f "$1/modules/$m.ko" ]] || return 1; done
}

print_kernel() { # the VM_* lines of extracted kernel dir $1 ($2 package, $3 version)
    local k=$1/vmlinuz
    [[ -f $1/vmlinux ]] && k=$1/vmlinux
    echo "VM_KERNEL=$k"
    echo "VM_MODULES=$1/modules"
    echo "VM_BUSYBOX=$BUSYBOX"
    echo "VM_KERNEL_PKG=$2"
    echo "VM_KERNEL_VERSION=$3"
    tools_lines
}

PKG="${GANTRY_VM_KERNEL_PKG:-}"
if [[ -z $PKG ]]; then
    # Fast path: already extracted from a previous run.
    if [[ -f "$CACHE/current" ]]; then
        read -r PKG VER < "$CACHE/current" || true
        if [[ -n ${PKG:-} ]] && has_modules "$CACHE/$PKG-$VER"; then
            print_kernel "$CACHE/$PKG-$VER" "$PKG" "$VER"
            exit 0
        fi
    fi
    PKG=$PINNED_PKG
    if [[ -z $(kernel_candidate "$PKG") ]]; then apt_update; fi
    if [[ -z $(kernel_candidate "$PKG") ]]; then
        # The pinned ABI was retired from the archive: follow the metapackage.
        PKG=$(apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}')
        [[ -n $PKG ]] || die "neither $PINNED_PKG nor linux-image-amd64 is known to apt (is this Debian bookworm?)"
        log "$PINNED_PKG not available, using $PKG"
    fi
fi
VER=$(kernel_candidate "$PKG")
if [[ -z $VER ]]; then apt_update; VER=$(kernel_candidate "$PKG"); fi
[[ -n $VER ]] || die "apt knows no package $PKG"
DIR="$CACHE/$PKG-$VER"

if ! has_modules "$DIR"; then
    if [[ -f "$DIR/ok" ]]; then
        # Extracted before with fewer modules: add the missing ones, leave the rest (a
        # run in another checkout may be using them).
        log "$DIR lacks a module of: ${MODULES[*]}"
        rm -rf "$DIR/dl" "$DIR/x"
    else
        rm -rf "$DIR"
    fi
    mkdir -p "$DIR/dl" "$DIR/modules"
    log "downloading $PKG=$VER into $DIR"
    # _apt cannot write into root-owned dirs; download as root into our dir.
    ( cd "$DIR/dl" && apt-get download -qq "$PKG=$VER" 2>&1 | grep -v 'unsandboxed' >&2 || true )
    deb=$(ls "$DIR"/dl/*.deb 2>/dev/null | head -1 || true)
    if [[ -z $deb ]]; then
        apt_update
        ( cd "$DIR/dl" && apt-get download -qq "$PKG=$VER" 2>&1 | grep -v 'unsandboxed' >&2 || true )
        deb=$(ls "$DIR"/dl/*.deb 2>/dev/null | head -1 || true)
    fi
    [[ -n $deb ]] || die "apt-get download $PKG=$VER failed"
    log "extracting $(basename "$deb")"
    dpkg-deb -x "$deb" "$DIR/x"
    if [[ ! -f "$DIR/vmlinuz" ]]; then
        vmlinuz=$(ls "$DIR"/x/boot/vmlinuz-* 2>/dev/null | head -1 || true)
        [[ -n $vmlinuz ]] || die "$deb has no /boot/vmlinuz-*"
        mv "$vmlinuz" "$DIR/vmlinuz"
        # Also keep the uncompressed ELF vmlinux: qemu boots it directly (PVH), which
        # skips the in-guest xz decompression that costs ~3 s under TCG.
        for off in $(LC_ALL=C grep -abo $'\xfd7zXZ' "$DIR/vmlinuz" | cut -d: -f1); do
            tail -c +$((off + 1)) "$DIR/vmlinuz" | xz -dcq --single-stream > "$DIR/vmlinux.tmp" 2>/dev/null || true
            if [[ $(head -c 4 "$DIR/vmlinux.tmp" | od -An -tx1 | tr -d ' ') == 7f454c46 ]]; then
                mv "$DIR/vmlinux.tmp" "$DIR/vmlinux"; break
            fi
        done
        rm -f "$DIR/vmlinux.tmp"
        [[ -f "$DIR/vmlinux" ]] || log "could not extract an ELF vmlinux; booting the compressed vmlinuz (slower)"
    fi
    for m in "${MODULES[@]}"; do
        [[ -f "$DIR/modules/$m.ko" ]] && continue
        f=$(find "$DIR/x/lib/modules" "$DIR/x/usr/lib/modules" -name "$m.ko*" 2>/dev/null | head -1 || true)
        [[ -n $f ]] || die "$deb has no module $m.ko (kernel built without CONFIG_CAN?)"
        case $f in
            *.ko) cp "$f" "$DIR/modules/$m.ko" ;;
            *.ko.xz) command -v xz >/dev/null || die "module $f is xz-compressed; install xz-utils"
                     xz -dc "$f" > "$DIR/modules/$m.ko" ;;
            *.ko.zst) command -v zstd >/dev/null || die "module $f is zstd-compressed; install zstd"
                      zstd -qdc "$f" > "$DIR/modules/$m.ko" ;;
            *.ko.gz) gzip -dc "$f" > "$DIR/modules/$m.ko" ;;
            *) die "unknown module format $f" ;;
        esac
    done
    # Keep only what we use: the full tree is ~400 MB.
    rm -rf "$DIR/x" "$DIR/dl"
    touch "$DIR/ok"
fi
if [[ -z ${GANTRY_VM_KERNEL_PKG:-} ]]; then echo "$PKG $VER" > "$CACHE/current"; fi
print_kernel "$DIR" "$PKG" "$VER"
