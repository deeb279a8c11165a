#!/usr/bin/env bash
# Run a command inside a throw-away QEMU VM (virtme-ng, TCG) that has real socketcan buses
# vcan0..vcan{N-1} up. The guest sees the host filesystem read-only at the same paths (9p), except
# the repo and any --rwdir, which are shared read-write, so result files written there land on the
# host. The guest has NO network device (qemu -net none).
#
#   scripts/vm_run.sh [options] -- CMD [ARGS...]
#     --timeout S       whole run, boot included (default 300); on expiry qemu is killed -> exit 124
#     --vcan N          number of vcan buses to create (default 3: vcan0 vcan1 vcan2)
#     --fd              give every vcan bus the CAN FD MTU (ip link set vcanN mtu 72): it then carries CAN FD
#                       frames (python-can fd=True) as well as classic ones
#     --rwdir DIR       extra host dir shared read-write (repeatable; the repo always is)
#     --env K=V         environment variable for CMD in the guest (repeatable)
#     --memory M        guest memory (default 2G)      --cpus N   guest vCPUs (default 2)
#     --status-file F   write key=value lines (result, rc, wall_s, boot_s, reason) to F
#     --check           only check that a VM could be started (no boot): exit 0 or 77
#     --quiet           no "vm_run:" progress lines (errors and the summary line still go to stderr)
# Inside the guest: cwd = the caller's cwd, PATH starts with <repo>/.venv/bin, VIRTUAL_ENV is set,
# HOME is a guest-only tmpfs dir, CDPR_IN_VM=1, PYTHONDONTWRITEBYTECODE=1, PYTHONUNBUFFERED=1.
#
# Exit codes: CMD's own exit code, or
#   77  cannot start the VM (qemu/vng/kernel/busybox missing, or the guest never came up);
#       stderr has "vm_run: VM-UNAVAILABLE: <reason>"
#   78  the guest booted but modprobe vcan / ip link setup failed (a real failure, not a skip)
#   124 timeout (qemu killed)      125 usage or internal error
# Environment: VM_KERNEL=/boot/vmlinuz-X forces a kernel; VM_KVM=1 tries KVM (hangs on this host).
set -uo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd -P)
T0=$(date +%s.%N)

TIMEOUT=300
NVCAN=3
VCAN_MTU=""
MEM=2G
CPUS=2
QUIET=0
CHECK_ONLY=0
STATUS_FILE=""
RWDIRS=()
ENVS=()

usage() { sed -n '2,27p' "$0" | sed 's/^# \{0,1\}//' >&2; exit 125; }
say() { [ "$QUIET" = 1 ] || echo "vm_run: $*" >&2; }
elapsed() { awk -v a="$T0" -v b="$(date +%s.%N)" 'BEGIN{printf "%.1f", b-a}'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --timeout) TIMEOUT=${2:?}; shift 2 ;;
        --vcan) NVCAN=${2:?}; shift 2 ;;
        --fd) VCAN_MTU=72; shift ;;
        --rwdir) [ -d "${2:?}" ] || { echo "vm_run: --rwdir $2: no such directory" >&2; exit 125; }
                 RWDIRS+=("$(cd "$2" && pwd -P)"); shift 2 ;;
        --env) ENVS+=("${2:?}"); shift 2 ;;
        --memory) MEM=${2:?}; shift 2 ;;
        --cpus) CPUS=${2:?}; shift 2 ;;
        --status-file) STATUS_FILE=${2:?}; shift 2 ;;
        --check) CHECK_ONLY=1; shift ;;
        --quiet|-q) QUIET=1; shift ;;
        -h|--help) usage ;;
        --) shift; break ;;
        *) echo "vm_run: unknown option $1 (use -- before the command)" >&2; exit 125 ;;
    esac
done
if [ "$CHECK_ONLY" = 0 ] && [ $# -eq 0 ]; then usage; fi
case "$TIMEOUT" in ''|*[!0-9.]*) echo "vm_run: bad --timeout $TIMEOUT" >&2; exit 125 ;; esac
case "$NVCAN" in ''|*[!0-9]*) echo "vm_run: bad --vcan $NVCAN" >&2; exit 125 ;; esac

status() {  # key=value lines for callers (tests/vmutil.py)
    [ -n "$STATUS_FILE" ] || return 0
    { for kv in "$@"; do printf '%s\n' "$kv"; done; } > "$STATUS_FILE"
}
unavailable() {
    echo "vm_run: VM-UNAVAILABLE: $*" >&2
    status result=unavailable rc=77 "wall_s=$(elapsed)" "reason=$*"
    exit 77
}

# ---------------------------------------------------------------- preflight: can a VM start?
QEMU=$(command -v qemu-system-x86_64 || true)
[ -n "$QEMU" ] || unavailable "qemu-system-x86_64 not installed (run scripts/install_vm_deps.sh)"
VNG="$REPO/.venv/bin/vng"
[ -x "$VNG" ] || unavailable "virtme-ng not in $REPO/.venv (run scripts/install_vm_deps.sh)"
[ -x "$REPO/.venv/bin/python" ] || unavailable "$REPO/.venv/bin/python missing (run scripts/bootstrap.sh)"
command -v busybox >/dev/null || [ -x /bin/busybox ] || [ -x /usr/bin/busybox ] ||
    unavailable "busybox not installed (virtme-ng needs it for its initramfs; run scripts/install_vm_deps.sh)"

kernel_ok() {  # $1 = vmlinuz path: readable and its modules tree has vcan + can-raw
    local v=${1#*/vmlinuz-}
    [ -r "$1" ] &&
        compgen -G "/lib/modules/$v/kernel/drivers/net/can/vcan.ko*" >/dev/null &&
        compgen -G "/lib/modules/$v/kernel/net/can/can-raw.ko*" >/dev/null
}
KERNEL=""
if [ -n "${VM_KERNEL:-}" ]; then
    kernel_ok "$VM_KERNEL" || unavailable "VM_KERNEL=$VM_KERNEL unreadable or has no /lib/modules/<ver> with vcan.ko"
    KERNEL=$VM_KERNEL
else
    while read -r k; do
        if kernel_ok "$k"; then KERNEL=$k; break; fi
    done < <(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V -r)
    [ -n "$KERNEL" ] ||
        unavailable "no /boot/vmlinuz-<ver> with /lib/modules/<ver>/kernel/drivers/net/can/vcan.ko (install linux-image-amd64)"
fi
if [ "$CHECK_ONLY" = 1 ]; then
    say "VM available: kernel $KERNEL, $QEMU, $VNG"
    status result=available rc=0 "kernel=$KERNEL"
    exit 0
fi

# ---------------------------------------------------------------- state dir + guest script
STATE=$(mktemp -d "${TMPDIR:-/tmp}/vm_run.XXXXXX") || { echo "vm_run: mktemp failed" >&2; exit 125; }
STATE=$(cd "$STATE" && pwd -P)
CWD=$(pwd -P)

GUEST="$STATE/guest.sh"
{
    echo '#!/bin/bash'
    echo "# generated by scripts/vm_run.sh"
    printf 'STATE=%q\n' "$STATE"
    printf 'NVCAN=%q\n' "$NVCAN"
    printf 'VCAN_MTU=%q\n' "$VCAN_MTU"
    cat <<'EOF'
: > "$STATE/booted"
vcan_setup() {
    modprobe can || return 1
    modprobe can-raw || return 1
    modprobe vcan || return 1
    local i=0
    while [ "$i" -lt "$NVCAN" ]; do
        ip link add dev "vcan$i" type vcan || return 1
        if [ -n "$VCAN_MTU" ]; then ip link set "vcan$i" mtu "$VCAN_MTU" || return 1; fi
        ip link set up "vcan$i" || return 1
        i=$((i + 1))
    done
}
setup_err=$(vcan_setup 2>&1) || {
    printf '%s\n' "$setup_err" > "$STATE/setup_error"
    echo "vm_run: guest: vcan setup failed: $setup_err" >&2
    echo 78 > "$STATE/rc"
    exit 78
}
: > "$STATE/vcan_ready"
mkdir -p /tmp/vm-home
export HOME=/tmp/vm-home CDPR_IN_VM=1 PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
EOF
    printf 'export VIRTUAL_ENV=%q\n' "$REPO/.venv"
    printf 'export PATH=%q:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin\n' "$REPO/.venv/bin"
    for kv in ${ENVS[@]+"${ENVS[@]}"}; do printf 'export %q\n' "$kv"; done
    printf 'cd %q || { echo "vm_run: guest: cannot cd to %q" >&2; echo 125 > "$STATE/rc"; exit 125; }\n' "$CWD" "$CWD"
    printf '%q ' "$@"; echo
    cat <<'EOF'
rc=$?
echo "$rc" > "$STATE/rc"
exit "$rc"
EOF
} > "$GUEST"
chmod +x "$GUEST"

# ---------------------------------------------------------------- boot
VNG_ARGS=(--run "$KERNEL" --force-9p --user root --memory "$MEM" --cpus "$CPUS"
          --rwdir "$REPO" --rwdir "$STATE")
for d in ${RWDIRS[@]+"${RWDIRS[@]}"}; do VNG_ARGS+=(--rwdir "$d"); done
[ "${VM_KVM:-0}" = 1 ] || VNG_ARGS+=(--disable-kvm)
VNG_ARGS+=("--qemu-opts=-pidfile $STATE/qemu.pid" --exec "bash $GUEST")

# qemu opens /proc/self/fd/1 and /proc/self/fd/2 with O_TRUNC: if our stdout/stderr were regular
# files they would be overwritten from offset 0. Give it FIFOs and copy them out.
mkfifo "$STATE/out.fifo" "$STATE/err.fifo"
cat < "$STATE/out.fifo" & CAT_PID=$!
tee "$STATE/stderr.log" < "$STATE/err.fifo" >&2 & TEE_PID=$!

VNG_PID=""
QEMU_PID=""
BOOT_AT=""
cleanup_qemu() {  # kill only what we started: qemu (by its pidfile PID) and the vng process group
    local q=""
    [ -s "$STATE/qemu.pid" ] && q=$(tr -dc '0-9' < "$STATE/qemu.pid")
    [ -n "$q" ] && QEMU_PID=$q
    if [ -n "$QEMU_PID" ] && kill -0 "$QEMU_PID" 2>/dev/null; then
        kill -TERM "$QEMU_PID" 2>/dev/null
        for _ in 1 2 3 4 5 6 7 8 9 10; do kill -0 "$QEMU_PID" 2>/dev/null || break; sleep 0.2; done
        kill -KILL "$QEMU_PID" 2>/dev/null
    fi
    if [ -n "$VNG_PID" ] && kill -0 "$VNG_PID" 2>/dev/null; then
        kill -TERM -- "-$VNG_PID" 2>/dev/null || kill -TERM "$VNG_PID" 2>/dev/null
        sleep 0.2
        kill -KILL -- "-$VNG_PID" 2>/dev/null || kill -KILL "$VNG_PID" 2>/dev/null
    fi
}
finish() {
    wait "$CAT_PID" "$TEE_PID" 2>/dev/null
    [ -n "${KEEP_STATE:-}" ] || rm -rf "$STATE"
}
on_signal() {
    # the caller may be gone with our stdout/stderr pipes (a killed test run): a write there must not end this
    # script (SIGPIPE) before qemu is killed, so ignore SIGPIPE and kill first, then say so
    trap '' PIPE
    cleanup_qemu
    echo "vm_run: interrupted, qemu killed" >&2
    status result=interrupted rc=130 "wall_s=$(elapsed)"
    finish
    exit 130
}
trap on_signal INT TERM HUP

say "booting $KERNEL (TCG, ${CPUS} vCPU, $MEM, vcan0..vcan$((NVCAN - 1))${VCAN_MTU:+ mtu $VCAN_MTU}), timeout ${TIMEOUT}s"
# setsid: vng (and the sh, virtme-run, qemu below it) get their own process group = VNG_PID.
# TMPDIR: vng's virtme_ret* temp files go into STATE and are removed with it.
PATH="$REPO/.venv/bin:$PATH" TMPDIR="$STATE" setsid "$VNG" "${VNG_ARGS[@]}" </dev/null >"$STATE/out.fifo" 2>"$STATE/err.fifo" &
VNG_PID=$!

DEADLINE=$(awk -v a="$T0" -v t="$TIMEOUT" 'BEGIN{printf "%.3f", a+t}')
TIMED_OUT=0
while kill -0 "$VNG_PID" 2>/dev/null; do
    if [ -z "$BOOT_AT" ] && [ -e "$STATE/booted" ]; then
        BOOT_AT=$(elapsed)
        say "guest up after ${BOOT_AT}s"
    fi
    if [ -z "$QEMU_PID" ] && [ -s "$STATE/qemu.pid" ]; then QEMU_PID=$(tr -dc '0-9' < "$STATE/qemu.pid"); fi
    if awk -v d="$DEADLINE" -v n="$(date +%s.%N)" 'BEGIN{exit !(n>=d)}'; then TIMED_OUT=1; break; fi
    sleep 0.2
done
if [ "$TIMED_OUT" = 1 ]; then
    cleanup_qemu
    wait "$VNG_PID" 2>/dev/null
    WALL=$(elapsed)
    if [ -z "$BOOT_AT" ] && [ ! -e "$STATE/booted" ]; then
        reason="guest did not boot within ${TIMEOUT}s (qemu killed); last stderr: $(tail -c 300 "$STATE/stderr.log" | tr '\n' ' ')"
        finish
        unavailable "$reason"
    fi
    echo "vm_run: TIMEOUT after ${TIMEOUT}s (guest was up after ${BOOT_AT:-?}s); qemu ${QEMU_PID:-?} killed" >&2
    status result=timeout rc=124 "wall_s=$WALL" "boot_s=${BOOT_AT:-}" "reason=timeout after ${TIMEOUT}s"
    finish
    echo "vm_run: wall ${WALL}s rc=124 (timeout)" >&2
    exit 124
fi
wait "$VNG_PID"; VNG_RC=$?
[ -n "$BOOT_AT" ] || { [ -e "$STATE/booted" ] && BOOT_AT=$(elapsed); }
WALL=$(elapsed)
# vng is done; make sure nothing of ours survives (normally a no-op).
cleanup_qemu

if [ ! -e "$STATE/booted" ]; then
    reason="guest never ran its init script (vng exit $VNG_RC); last stderr: $(tail -c 400 "$STATE/stderr.log" | tr '\n' ' ')"
    finish
    unavailable "$reason"
fi
if [ -s "$STATE/rc" ]; then
    RC=$(tr -dc '0-9' < "$STATE/rc")
else
    RC=$VNG_RC
    [ "$RC" != 0 ] || RC=1
    echo "vm_run: guest ended without an exit status (kernel panic / OOM / poweroff?); vng exit $VNG_RC" >&2
fi
if [ "$RC" = 78 ] && [ -e "$STATE/setup_error" ]; then
    status result=vcan_setup_failed rc=78 "wall_s=$WALL" "boot_s=$BOOT_AT" \
        "reason=vcan setup failed in guest: $(tr '\n' ' ' < "$STATE/setup_error")"
else
    status result=ran "rc=$RC" "wall_s=$WALL" "boot_s=$BOOT_AT"
fi
finish
echo "vm_run: wall ${WALL}s (guest up at ${BOOT_AT}s) rc=$RC" >&2
exit "$RC"
