#!/usr/bin/env bash
# Prepare everything the vcan VM needs; idempotent and fast once cached.
#
#  * host tools: qemu-system-x86_64, a static busybox, cpio, gzip
#    (installed with apt-get unless CI=true or GANTRY_VM_NO_INSTALL=1, in
#    which case a missing tool is an error that names the exact command);
#  * a Debian kernel with CAN modules: the .deb is fetched with
#    `apt-get download` into the cache and vmlinuz plus can.ko, can-raw.ko,
#    can-dev.ko and vcan.ko are extracted (decompressed if .ko.xz/.ko.zst).
#
# On success prints KEY=VALUE lines on stdout (diagnostics go to stderr):
#   VM_KERNEL=<vmlinuz>  VM_MODULES=<dir with the four .ko>  VM_BUSYBOX=<path>
#   VM_KERNEL_PKG=<package>  VM_KERNEL_VERSION=<deb version>
#
# Environment:
#   GANTRY_VM_CACHE       cache dir (default ${XDG_CACHE_HOME:-$HOME/.cache}/gantry-hil-vm)
#   GANTRY_VM_KERNEL_PKG  kernel package (default linux-image-6.1.0-58-amd64,
#                         falling back to what linux-image-amd64 depends on)
#   GANTRY_VM_NO_INSTALL  1: never apt-get install, only report
set -euo pipefail

log() { echo "vm/prepare: $*" >&2; }
die() { echo "vm/prepare: ERROR: $*" >&2; exit 1; }

CACHE="${GANTRY_VM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gantry-hil-vm}"
PINNED_PKG="linux-image-6.1.0-58-amd64"
MODULES=(can can-raw can-dev vcan)
APT_PKGS_MSG="apt-get update && apt-get install -y --no-install-recommends qemu-system-x86 busybox-static cpio gzip xz-utils"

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

# ---- host tools -------------------------------------------------------------
missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
static_busybox >/dev/null || missing+=(busybox-static)
command -v cpio >/dev/null || missing+=(cpio)
command -v gzip >/dev/null || missing+=(gzip)
command -v xz >/dev/null || missing+=(xz-utils)
command -v dpkg-deb >/dev/null || die "dpkg-deb not found: the VM harness needs a Debian-based host"
command -v ldd >/dev/null || missing+=(libc-bin)
if ((${#missing[@]})); then
    if [[ $no_install == 1 ]]; then
        die "missing prerequisite package(s): ${missing[*]}. Install with: $APT_PKGS_MSG"
    fi
    [[ $(id -u) == 0 ]] || die "missing prerequisite package(s): ${missing[*]}; not root, so run: sudo sh -c '$APT_PKGS_MSG'"
    apt_update
    log "apt-get install ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2 \
        || die "apt-get install ${missing[*]} failed"
fi
BUSYBOX=$(static_busybox) || die "no static busybox after install (need package busybox-static)"

# ---- kernel -----------------------------------------------------------------
mkdir -p "$CACHE"
exec 9>"$CACHE/.lock"
flock 9

kernel_candidate() { # prints the candidate version of package $1, empty if none
    apt-cache policy "$1" 2>/dev/null | awk '/Candidate:/ {print $2}' | grep -v '(none)' || true
}

PKG="${GANTRY_VM_KERNEL_PKG:-}"
if [[ -z $PKG ]]; then
    # Fast path: already extracted from a previous run.
    if [[ -f "$CACHE/current" ]]; then
        read -r PKG VER < "$CACHE/current" || true
        if [[ -n ${PKG:-} && -f "$CACHE/$PKG-$VER/ok" ]]; then
            d="$CACHE/$PKG-$VER"
            k=$d/vmlinuz; [[ -f $d/vmlinux ]] && k=$d/vmlinux
            echo "VM_KERNEL=$k"; echo "VM_MODULES=$d/modules"; echo "VM_BUSYBOX=$BUSYBOX"
            echo "VM_KERNEL_PKG=$PKG"; echo "VM_KERNEL_VERSION=$VER"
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

if [[ ! -f "$DIR/ok" ]]; then
    rm -rf "$DIR"; mkdir -p "$DIR/dl" "$DIR/modules"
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
    for m in "${MODULES[@]}"; do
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
k=$DIR/vmlinuz; [[ -f $DIR/vmlinux ]] && k=$DIR/vmlinux
echo "VM_KERNEL=$k"
echo "VM_MODULES=$DIR/modules"
echo "VM_BUSYBOX=$BUSYBOX"
echo "VM_KERNEL_PKG=$PKG"
echo "VM_KERNEL_VERSION=$VER"
