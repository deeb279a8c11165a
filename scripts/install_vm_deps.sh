#!/usr/bin/env bash
# Idempotent install of what scripts/vm_run.sh needs to boot a small QEMU VM with real socketcan vcan:
#   - Debian packages: qemu-system-x86 (TCG emulator), linux-image-amd64 (a distro kernel whose
#     /lib/modules tree has vcan.ko, can.ko, can-raw.ko), busybox-static (virtme-ng builds its tiny
#     initramfs from it), kmod (modprobe in the guest), iproute2 (ip link add ... type vcan).
#   - virtme-ng, pinned below, into the project's .venv (so the version lives in one place with
#     the rest of the Python tooling; vm_run.sh runs .venv/bin/vng).
# A second run with everything present does nothing (no apt-get update, no pip).
# Needs root for apt (CI and the dev machines run as root). Exit 0 when the VM can be started.
set -euo pipefail
cd "$(dirname "$0")/.."

VIRTME_NG_VERSION=1.42
APT_PKGS=(qemu-system-x86 linux-image-amd64 busybox-static kmod iproute2)

log() { echo "install_vm_deps: $*" >&2; }

# --- Debian packages --------------------------------------------------------------------------
missing=()
for p in "${APT_PKGS[@]}"; do
    st=$(dpkg-query -W -f='${db:Status-Status}' "$p" 2>/dev/null || true)
    [ "$st" = installed ] || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    log "installing Debian packages: ${missing[*]}"
    SUDO=""
    [ "$(id -u)" -eq 0 ] || SUDO="sudo"
    export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -q >/dev/null
    # --no-install-recommends: no firmware, GUI or network extras; enough for -display none TCG boots.
    $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}" >/dev/null
fi

# --- virtme-ng in the project venv ------------------------------------------------------------
if [ ! -x .venv/bin/python ]; then
    log ".venv missing: running scripts/bootstrap.sh"
    bash scripts/bootstrap.sh
fi
have=$(.venv/bin/python - <<'EOF' 2>/dev/null || true
from importlib.metadata import version
print(version("virtme-ng"))
EOF
)
if [ "$have" != "$VIRTME_NG_VERSION" ] || [ ! -x .venv/bin/vng ]; then
    log "installing virtme-ng==$VIRTME_NG_VERSION into .venv (had: ${have:-none})"
    .venv/bin/python -m pip install -q "virtme-ng==$VIRTME_NG_VERSION"
fi

# --- sanity: a kernel image whose modules include vcan -----------------------------------------
ok=""
for k in /boot/vmlinuz-*; do
    [ -r "$k" ] || continue
    v=${k#/boot/vmlinuz-}
    if compgen -G "/lib/modules/$v/kernel/drivers/net/can/vcan.ko*" >/dev/null &&
       compgen -G "/lib/modules/$v/kernel/net/can/can-raw.ko*" >/dev/null; then
        ok=$k
    fi
done
if [ -z "$ok" ]; then
    log "ERROR: no /boot/vmlinuz-* with matching /lib/modules/<ver>/.../vcan.ko and can-raw.ko"
    exit 1
fi
log "ok (kernel $ok, virtme-ng $VIRTME_NG_VERSION in .venv)"
