"""The systemd drop-in that binds cdpr-rt.service to the rig's CAN devices (`cdpr-rt service --print-unit-dropin`)."""

from __future__ import annotations

import configparser
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cdpr_rt.config import read_rig_dict
from cdpr_rt.errors import ConfigError
from cdpr_rt.runtime.unit_dropin import device_unit, socketcan_channels, systemd_escape, unit_dropin

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "config" / "systemd" / "cdpr-rt.service"
SOCKETCAN_RIG = ROOT / "config" / "rig_planar4_socketcan.toml"


def _cli_dropin(rig: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", "service", "--print-unit-dropin", "--rig", str(rig)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


def _unit_section(text: str) -> dict:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str
    cp.read_string(text)
    return dict(cp["Unit"])


def test_dropin_names_every_socketcan_channel_of_the_rig():
    raw = read_rig_dict(SOCKETCAN_RIG)
    channels = [b["channel"] for b in raw["can"]["buses"].values() if b.get("interface") == "socketcan"]
    assert channels == ["can0", "can1", "can2"]
    r = _cli_dropin(SOCKETCAN_RIG)
    assert r.returncode == 0, r.stderr
    assert r.stdout == unit_dropin(raw, str(SOCKETCAN_RIG))
    u = _unit_section(r.stdout)
    want = [f"sys-subsystem-net-devices-{c}.device" for c in channels]
    assert u["BindsTo"].split() == want and u["After"].split() == want


def test_dropin_follows_python_can_configuration_and_skips_other_interfaces(monkeypatch, tmp_path):
    import can

    monkeypatch.setattr(can, "rc", {})
    for name in list(os.environ):
        if name.startswith("CAN_"):
            monkeypatch.delenv(name)
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(tmp_path / "can.conf")])
    (tmp_path / "can.conf").write_text("[rigctx]\ninterface = socketcan\nchannel = can-x\n")
    raw = {
        "can": {
            "buses": {
                "a": {"context": "rigctx", "bitrate": 1_000_000},  # interface and channel from the config file
                "b": {"interface": "socketcan", "channel": "can1"},
                "c": {"interface": "socketcan", "channel": "can1"},  # the same device once
                "s": {"interface": "sim_bus", "channel": "sensors"},
            }
        }
    }
    assert socketcan_channels(raw) == ["can-x", "can1"]
    assert device_unit("can-x") == r"sys-subsystem-net-devices-can\x2dx.device"
    if shutil.which("systemd-escape"):
        for name in ("can-x", ".odd", "can0", "a b/c"):
            out = subprocess.run(["systemd-escape", name], capture_output=True, text=True, check=True).stdout
            assert systemd_escape(name) == out.strip()
    text = unit_dropin({"can": {"buses": {"s": raw["can"]["buses"]["s"]}}}, "sim.toml")
    assert "[Unit]" not in text and "no socketcan bus" in text
    with pytest.raises(ConfigError, match="socketcan bus needs a channel") as e:
        socketcan_channels({"can": {"buses": {"a": {"interface": "socketcan"}}}})
    assert e.value.key == "can.buses.a.channel"
    r = _cli_dropin(tmp_path / "missing.toml")
    assert r.returncode == 2 and "missing.toml" in r.stderr and r.stdout == ""


def _verify(unit_text: str, dropin: str | None, root: Path):
    """systemd-analyze verify of the unit (and drop-in) in a scratch root, as tests/test_service.py does."""
    sysdir = next((c for c in ("/usr/lib/systemd/system", "/lib/systemd/system") if Path(c).is_dir()), None)
    assert sysdir, "no system unit directory to copy"
    shutil.copytree(sysdir, root / sysdir.lstrip("/"), symlinks=True)
    etc = root / "etc/systemd/system"
    etc.mkdir(parents=True)
    (etc / "cdpr-rt.service").write_text(unit_text)
    if dropin is not None:
        (etc / "cdpr-rt.service.d").mkdir()
        (etc / "cdpr-rt.service.d" / "can.conf").write_text(dropin)
    exe = root / "opt/cdpr-rt/.venv/bin/cdpr-rt"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    r = subprocess.run(
        ["systemd-analyze", "verify", "--man=no", "--generators=no", f"--root={root}", "cdpr-rt.service"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    return r.returncode, [
        line for line in (r.stdout + r.stderr).splitlines() if "cdpr-rt" in line or "can.conf" in line
    ]


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None,
    reason="systemd-analyze not installed (scripts/install_service_test_deps.sh installs it)",
)
def test_systemd_analyze_verify_accepts_unit_with_dropin(tmp_path):
    dropin = unit_dropin(read_rig_dict(SOCKETCAN_RIG), str(SOCKETCAN_RIG))
    rc, complaints = _verify(UNIT.read_text(), dropin, tmp_path / "good")
    assert rc == 0 and complaints == [], complaints
    # the check can fail: a misspelt directive in the drop-in is reported
    rc, complaints = _verify(UNIT.read_text(), re.sub("BindsTo=", "BindsToo=", dropin), tmp_path / "bad")
    assert any("BindsToo" in c for c in complaints), complaints
