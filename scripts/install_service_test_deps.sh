#!/usr/bin/env bash
# Idempotent: install what tests/test_service*.py need beyond the venv, i.e. systemd-analyze (Debian package
# "systemd"). `systemd-analyze verify` works offline, without systemd running as PID 1 (containers, CI).
set -euo pipefail
if command -v systemd-analyze >/dev/null 2>&1; then
    echo "install_service_test_deps: systemd-analyze present ($(systemd-analyze --version | head -1))" >&2
    exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
    SUDO="sudo"
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends systemd
systemd-analyze --version | head -1
