"""The one schema of every rig key (cdpr_rt/rig_schema.py): bad keys refused with one line naming file, table and
key before any process starts; `cdpr-rt check`; resources in use; errors of the stand-in processes relayed."""

import json
import math
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from cdpr_rt import rig_schema
from cdpr_rt.config import ConfigError, load_rig, parse_rig, read_rig_dict

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "config"
SIM = CONFIG / "sim_planar4.toml"
SHIPPED = sorted(CONFIG.glob("*.toml"))


def _bad(tmp_path, body: str, base=SIM, name="bad.toml") -> Path:
    p = tmp_path / name
    p.write_text(f'extends = "{base}"\n{body}\n')
    return p


def _run_cli(args, tmp_path, timeout=120):
    """`cdpr-rt ARGS` from this worktree's interpreter, with TMPDIR in tmp_path/tmp: a started simulated rig
    would make its cdpr-rt-* directory (hub socket, robot status) there."""
    tmp = tmp_path / "tmp"
    tmp.mkdir(exist_ok=True)
    env = dict(os.environ, TMPDIR=str(tmp), CDPR_REALTIME_LIMIT="1e9")
    p = subprocess.run(
        [sys.executable, "-m", "cdpr_rt.cli", *map(str, args)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
    )
    return p, sorted(x.name for x in tmp.iterdir())


# ---- refused in-process, with the key and a suggestion --------------------------------------------------------
BAD = [
    # misspelled keys and tables: the nearest valid one is suggested
    ("[tension]\nt_mni = 10.0", "tension.t_mni", r"\[tension\] t_mni: unknown key; did you mean t_min\?"),
    (
        "[safety]\nloadcel_timeout = 5",
        "safety.loadcel_timeout",
        r"\[safety\] loadcel_timeout: unknown key; did you mean loadcell_timeout\?",
    ),
    ("[saftey]\nhold_time = 1.0", "saftey", r"\[saftey\]: unknown table; did you mean safety\?"),
    (
        "[can.buses.drives_a]\nbitrat = 500000",
        "can.buses.drives_a.bitrat",
        r"\[can.buses.drives_a\] bitrat: unknown key; did you mean bitrate\?",
    ),
    (
        "[control.outer]\nk_p = [1.0, 1.0, 1.0]",
        "control.outer.k_p",
        r"\[control.outer\] k_p: unknown key; did you "
        r"mean kp\?",
    ),
    # wrong types
    (
        '[can.buses.drives_a]\nbitrate = "fast"',
        "can.buses.drives_a.bitrate",
        r"\[can.buses.drives_a\] bitrate: expected an integer, got str 'fast'",
    ),
    ("[can.buses.sensors]\nfd = 1", "can.buses.sensors.fd", r"\[can.buses.sensors\] fd: expected true or false"),
    ('[vision]\nport = "5600"', "vision.port", r"\[vision\] port: expected an integer"),
    ("[safety]\nfault_action = 0", "safety.fault_action", r"\[safety\] fault_action: expected a string"),
    ('[can.drives]\nnodes = [1, 2, 3, "4"]', "can.drives.nodes", r"\[can.drives\] nodes: expected a list of integers"),
    # lengths: one per cable / DOF
    (
        "[can.drives]\nnodes = [1, 2, 3]",
        "can.drives.nodes",
        r"\[can.drives\] nodes: expected 4 values \(one per cable\), got 3",
    ),
    ("[can.drives]\nwinding_sign = [1, -1, 1]", "can.drives.winding_sign", r"winding_sign: expected 4 values"),
    ("[can.loadcells]\ngain = [0.01, 0.01]", "can.loadcells.gain", r"\[can.loadcells\] gain: expected 4 numbers"),
    ("[actuator]\ncomp_viscous = [0.5, 0.5]", "actuator.comp_viscous", r"comp_viscous: expected 4 numbers"),
    ("[control.outer]\nkp = [5.0, 5.0]", "control.outer.kp", r"\[control.outer\] kp: expected 3 numbers"),
    ("[sim_robot]\nloadcell_offset = [0.1, 0.2, 0.3, 0.4, 0.5]", "sim_robot.loadcell_offset", "expected 4 numbers"),
    # out of range, or not one of the choices
    ("[control]\nperiod = 0.5", "control.period", r"\[control\] period: must be <= 0.1, got 0.5"),
    ("[safety]\nsensor_wait = 0.95", "safety.sensor_wait", r"\[safety\] sensor_wait: must be <= 0.9"),
    ("[safety]\nvision_timeout = -1", "safety.vision_timeout", r"\[safety\] vision_timeout: must be > 0"),
    ("[can.loadcells]\nsync_lead = 1.5", "can.loadcells.sync_lead", r"sync_lead: must be < 1.0"),
    ("[can.buses.sensors]\nbudget_limit = 1.5", "can.buses.sensors.budget_limit", r"budget_limit: must be <= 1.0"),
    ("[can.drives]\nnodes = [1, 2, 3, 200]", "can.drives.nodes", r"nodes: all values must be <= 127"),
    ("[can.drives]\nwinding_sign = [1, -1, 2, -1]", "can.drives.winding_sign", r"list of 1 or -1"),
    ("[can]\ncontroller_node = 128", "can.controller_node", r"\[can\] controller_node: must be <= 127"),
    ("[can]\nheartbeat_period = 0", "can.heartbeat_period", r"\[can\] heartbeat_period: must be > 0"),
    ('[safety]\ndrive_watchdog = "maybe"', "safety.drive_watchdog", r"drive_watchdog: must be one of"),
    ('[vision]\ntransport = "carrier-pigeon"', "vision.transport", r"\[vision\] transport: must be one of"),
    (
        '[can.drives]\nbuses = ["drives_a", "drives_a", "drives_b", "drivesb"]',
        "can.drives.buses",
        r"'drivesb' is not a \[can.buses.NAME\] table; did you mean drives_b\?",
    ),
    ('[telemetry]\nlisten = "tcp/127.0.0.1"', "telemetry.listen", r"\[telemetry\] listen: bad endpoint"),
    ("[sim_robot]\nrealtime_plant_dt = 0.5", "sim_robot.realtime_plant_dt", r"realtime_plant_dt: must be <= 0.01"),
]


@pytest.mark.parametrize("body,key,msg", BAD, ids=[b[1] for b in BAD])
def test_a_bad_key_is_refused_naming_file_table_and_key(tmp_path, body, key, msg):
    p = _bad(tmp_path, body)
    with pytest.raises(ConfigError, match=msg) as ei:
        load_rig(p)
    assert ei.value.key == key and ei.value.source == str(p)
    assert str(ei.value).startswith(f"{p}: ") and "\n" not in str(ei.value)


def test_an_error_in_a_base_file_names_that_file(tmp_path):
    base = _bad(tmp_path, "[tension]\nt_mni = 3.0", name="base.toml")
    top = _bad(tmp_path, '[rig]\nname = "top"', base=base, name="top.toml")
    with pytest.raises(ConfigError, match=r"base.toml: \[tension\] t_mni: unknown key; did you mean t_min\?") as ei:
        load_rig(top)
    assert ei.value.source.endswith("base.toml")


def test_missing_required_keys_and_tables():
    d = read_rig_dict(SIM)
    del d["can"]["drives"]["protocol"]
    with pytest.raises(ConfigError, match=r"\[can.drives\] protocol: missing required key"):
        rig_schema.validate(d, "x.toml")
    d = read_rig_dict(SIM)
    del d["can"]["loadcells"]
    with pytest.raises(ConfigError, match=r"\[can\]: missing \[can.loadcells\]"):
        rig_schema.validate(d, "x.toml")
    d = read_rig_dict(SIM)
    del d["control"]["outer"]
    with pytest.raises(ConfigError, match=r"\[control.outer\]: missing required table"):
        rig_schema.validate(d, "x.toml")


def test_keys_of_another_kind(tmp_path):
    """[trajectory] keys belong to a kind: circle keys given beside kind = "csv" in the same file are refused;
    inherited through extends they are unused, and check says so."""
    csv = tmp_path / "path.csv"
    csv.write_text("t,x,y,phi\n0,0.1,0.55,0\n10,0.15,0.55,0\n")
    p = tmp_path / "same.toml"
    text = (CONFIG / "paper_planar4.toml").read_text().replace('kind = "circle"', f'kind = "csv"\nfile = "{csv}"')
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"\[trajectory\] center: used only with kind = 'circle', not 'csv'"):
        load_rig(p)
    q = _bad(tmp_path, f'[trajectory]\nkind = "csv"\nfile = "{csv}"', base=CONFIG / "paper_planar4.toml")
    rig = load_rig(q)
    assert rig.trajectory["kind"] == "csv"
    from cdpr_rt.runtime.check import check_rig

    res = check_rig(q)
    assert res["ok"], res["error"]
    center = next(k for k in res["keys"] if k["table"] == "trajectory" and k["key"] == "center")
    assert center["note"] == "unused with kind = 'csv'" and center["source"].endswith("paper_planar4.toml")
    # ODrive keys on a CiA 402 rig, in the same file: refused
    r = _bad(tmp_path, "[can.drives]\nencoder_ms = 1", name="odr.toml")
    with pytest.raises(ConfigError, match=r"\[can.drives\] encoder_ms: used only with protocol = 'odrive'"):
        load_rig(r)


def test_unknown_bus_keys_still_reach_python_can(tmp_path):
    """[can.buses.NAME] keys that are not ours go to can.Bus unchanged (only near misses of ours are refused)."""
    p = _bad(tmp_path, "[can.buses.sensors]\nlocal_loopback = true\nextra_python_can_option = 3")
    rig = load_rig(p)
    from drivers.bus import bus_kwargs

    kw = bus_kwargs("sensors", rig.raw["can"]["buses"]["sensors"])
    assert kw["local_loopback"] is True and kw["extra_python_can_option"] == 3


def test_config_error_classes_are_one_family():
    for cls in (ConfigError,):
        assert issubclass(cls, ConfigError) and issubclass(cls, ValueError)
        assert cls("x").key is None


# ---- defaults: the schema's are the code's ------------------------------------------------------------------------
def _schema_default(table, key, when=None):
    for k in rig_schema.KEYS:
        if k.table == table and k.key == key and (when is None or k.when == when):
            return k.default
    raise KeyError((table, key))


def test_schema_defaults_are_the_ones_the_code_uses():
    from cdpr_rt.safety.supervisor import SafetyConfig
    from cdpr_rt.telemetry.publisher import DEFAULT_RATES, settings_from_rig
    from cdpr_rt.telemetry.zenoh_session import DEFAULT_LISTEN
    from drivers.budget import DEFAULT_LIMIT
    from drivers.cia402 import cia402_options
    from drivers.loadcell import loadcell_options
    from drivers.odrive import odrive_options

    checked = 0
    d = SafetyConfig()
    for f in d.__dataclass_fields__:
        if f not in ("tension_ceiling", "max_winch_speed", "max_tilt", "max_yaw"):  # derived: checked below
            assert _schema_default("safety", f) == getattr(d, f), f
            checked += 1
    rig = read_rig_dict(SIM)
    for f in ("max_tilt", "max_yaw"):  # from [vision] max_angle: the dataclass has them for its default pi/2
        assert _schema_default("safety", f).fn({}) == pytest.approx(getattr(d, f)), f
    assert _schema_default("safety", "max_winch_speed").fn(rig) == pytest.approx(
        4.0 * rig["trajectory"]["max_speed"] / rig["actuator"]["pulley_radius"]
    )
    for key, v in cia402_options({}).items():
        assert _schema_default("can.drives", key, rig_schema.CIA) == v, key
        checked += 1
    for key, v in odrive_options({}).items():
        sd = _schema_default("can.drives", key, rig_schema.ODR)
        assert (sd is rig_schema.NONE) if v is None else sd == v, key
        checked += 1
    lo = loadcell_options({"can": {"loadcells": {"bus": "s"}}})
    assert _schema_default("can.loadcells", "dbc") == lo["dbc"]
    assert _schema_default("can.loadcells", "message") == lo["messages"][0]
    assert _schema_default("can.loadcells", "trigger") == lo["trigger"]
    assert _schema_default("can.loadcells", "sync_lead") == lo["sync_lead"]
    for key, v in DEFAULT_RATES.items():
        assert _schema_default("telemetry", key) == v
    st = settings_from_rig({})
    assert _schema_default("telemetry", "ring_capacity") == st["ring_capacity"]
    assert _schema_default("telemetry", "process") == st["process"]
    assert _schema_default("telemetry", "command_channel") == st["command_channel"]
    assert _schema_default("telemetry", "listen").fn({}) == DEFAULT_LISTEN
    assert _schema_default("telemetry", "listen").fn({"telemetry": {"connect": "tcp/127.0.0.1:1"}}) == []
    assert _schema_default("can.buses.*", "budget_limit") == DEFAULT_LIMIT
    checked += 14

    # the typed pieces of cdpr_rt/config.py: a rig with only the required keys gets the schema's defaults
    full = read_rig_dict(CONFIG / "paper_planar4.toml")
    minimal = {}
    for k in rig_schema.KEYS:
        src = rig_schema._get(full, k.table)
        if k.default is rig_schema.REQUIRED and k.when in (None, rig_schema.CIRCLE) and isinstance(src, dict):
            dst = minimal
            for part in k.table.split("."):
                dst = dst.setdefault(part, {})
            dst[k.key] = src[k.key]
    rig = parse_rig(minimal, "minimal.toml")
    typed = {
        "actuator": rig.actuator,
        "tension": rig.tension,
        "control": rig.control,
        "control.outer": rig.control["outer"],
        "control.rise": rig.control["rise"],
        "control.pid": rig.control["pid"],
        "trajectory": rig.trajectory,
        "simulation": rig.simulation,
        "plant": rig.plant,
    }
    for k in rig_schema.KEYS:
        if k.table not in typed or k.key not in typed[k.table] or k.default in (rig_schema.REQUIRED, rig_schema.NONE):
            continue
        want = k.default.fn(minimal) if isinstance(k.default, rig_schema.Derived) else k.default
        got = typed[k.table][k.key]
        got = got.tolist() if hasattr(got, "tolist") else got
        if isinstance(got, list) and not isinstance(want, list):
            want = [want] * len(got)  # a scalar default, one per cable / DOF
        if isinstance(want, (str, bool)):
            assert got == want, (k.table, k.key)
        else:
            assert got == pytest.approx(want), (k.table, k.key)
        checked += 1
    assert rig.body.gravity == _schema_default("dynamics", "gravity")
    # [vision] is read inside Runtime.configure (vis.number("max_age", 0.05, ...)): its defaults from the source
    import ast
    import re

    src = (ROOT / "cdpr_rt" / "runtime" / "loop.py").read_text()
    found = re.findall(r'vis\.(?:number|integer|string)\("(\w+)", ([^,)]+)', src)
    assert {k for k, _ in found} >= {"transport", "max_age", "port", "pose_std", "accel_std", "velocity"}
    for key, default in found:
        sd = _schema_default("vision", key)
        if isinstance(sd, rig_schema.Derived):  # e.g. max_speed = 2 x [trajectory] max_speed
            rig = read_rig_dict(SIM)
            assert sd.fn(rig) == pytest.approx(eval(default, {"math": math, "rig": load_rig(SIM)})), key
        elif default.startswith("math."):
            assert sd == pytest.approx(eval(default, {"math": math})), key
        else:
            assert sd == ast.literal_eval(default), key
        checked += 1
    # [sim_robot] literal defaults (sr.get("vision_latency", 0.0)), read by the simulated robot
    src = (ROOT / "sim_bus" / "sim_robot" / "robot.py").read_text()
    found = [(k, d) for k, d in re.findall(r'sr\.get\("(\w+)", ([^,()\[]+)\)', src)]  # literals only
    assert {k for k, _ in found} >= {"ideal", "vision_latency", "vision_noise", "loadcell_noise", "step_on_sync"}
    for key, default in found:
        assert _schema_default("sim_robot", key) == ast.literal_eval(default), key
        checked += 1
    assert checked > 80


# ---- cdpr-rt check ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_check_passes_every_shipped_rig_and_lists_every_key_with_its_source(path):
    from cdpr_rt.runtime.check import check_rig, render

    res = check_rig(path)
    assert res["ok"], res["error"]
    assert res["trajectory"]["ok"] and res["trajectory"]["samples"] > 1000
    keys = {(k["table"], k["key"]): k for k in res["keys"]}
    # every schema key of every table the rig has appears once (defaults included)
    for k in rig_schema.KEYS:
        if k.table in res_tables(res) and k.when is None:
            assert (k.table, k.key) in keys, (k.table, k.key)
    assert keys[("rig", "name")]["source"] == str(path)
    assert keys[("tension", "max_step")]["source"] == "default"
    text = render(res)
    assert "check: ok" in text and "[tension]" in text
    if "can" in read_rig_dict(path):
        assert set(res["budget"]) == set(read_rig_dict(path)["can"]["buses"])  # every bus of the rig
        assert all(b["ok"] and 0 <= b["load"] <= 0.7 for b in res["budget"].values())
        # every bus carries frames, but the FD rig's drives_b: it puts all four axes on drives_a
        idle = {name for name, b in res["budget"].items() if b["load"] == 0}
        fd_rigs = ("sim_planar4_fd.toml", "vcan_planar4_fd.toml")
        assert idle == ({"drives_b"} if path.name in fd_rigs else set()), idle
        first_frame = {"cia402": "RPDO1 axis0", "odrive": "Set_Input_Torque axis0"}
        assert "% of 1 Mbit/s" in text and first_frame[read_rig_dict(path)["can"]["drives"]["protocol"]] in text


def res_tables(res):
    return {k["table"] for k in res["keys"]}


def test_check_cli_shows_the_extends_chain_and_exits_2_on_a_bad_rig(tmp_path):
    p, _ = _run_cli(["check", "--rig", "config/vcan_planar4.toml", "--json"], tmp_path)
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["files"] == ["config/paper_planar4.toml", "config/sim_planar4.toml", "config/vcan_planar4.toml"]
    keys = {(k["table"], k["key"]): k for k in res["keys"]}
    assert keys[("can.buses.drives_a", "channel")] == {
        "table": "can.buses.drives_a",
        "key": "channel",
        "value": "vcan0",
        "source": "config/vcan_planar4.toml",
        "note": "",
        "type": "string or integer",
        "rule": "",
    }
    assert keys[("can.drives", "nodes")]["rule"] == ">= 0, <= 127, one per cable"
    assert keys[("can.buses.drives_a", "bitrate")]["source"] == "config/sim_planar4.toml"
    assert keys[("tension", "t_max")]["source"] == "config/paper_planar4.toml"
    assert keys[("safety", "tension_ceiling")]["value"] == pytest.approx(390.0)
    assert keys[("safety", "tension_ceiling")]["source"] == (
        "default (1.3 x [tension] t_max, at most 0.95 x the load cells' range)"
    )
    assert res["budget"]["drives_a"]["load"] == pytest.approx(0.506, abs=0.002)
    bad = _bad(tmp_path, "[tension]\nt_mni = 10.0")
    p, _ = _run_cli(["check", "--rig", bad], tmp_path)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [f"cdpr-rt check: {bad}: [tension] t_mni: unknown key; did you mean t_min?"]
    assert "Traceback" not in p.stdout + p.stderr


# ---- cdpr-rt run: refused before any process starts -----------------------------------------------------------
RUN_BAD = [
    ("[tension]\nt_mni = 10.0", "[tension] t_mni: unknown key; did you mean t_min?"),
    ('[can.buses.drives_a]\nbitrate = "fast"', "[can.buses.drives_a] bitrate: expected an integer"),
    ("[can.drives]\nnodes = [1, 2, 3]", "[can.drives] nodes: expected 4 values (one per cable), got 3"),
    ("[safety]\nsensor_wait = 2.0", "[safety] sensor_wait: must be <= 0.9, got 2.0"),
]


@pytest.mark.parametrize("body,msg", RUN_BAD, ids=["typo", "type", "length", "range"])
def test_run_refuses_a_bad_rig_in_one_line_before_starting_anything(tmp_path, body, msg):
    bad = _bad(tmp_path, body)
    p, made = _run_cli(["run", "--rig", bad, "--lockstep", "--duration", "1", "--quiet"], tmp_path)
    assert p.returncode == 2
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cdpr-rt run: {bad}: {msg}"), p.stderr
    assert "Traceback" not in p.stderr
    assert made == []  # no cdpr-rt-* directory: no hub socket, no robot was started


def test_a_budget_over_the_limit_is_refused_before_starting_anything(tmp_path):
    bad = _bad(tmp_path, '[can.drives]\nbuses = ["drives_a", "drives_a", "drives_a", "drives_a"]')
    p, made = _run_cli(["run", "--rig", bad, "--lockstep", "--duration", "1", "--quiet"], tmp_path)
    assert p.returncode == 2 and "CAN bus budget exceeded" in p.stderr and "RPDO1 axis3" in p.stderr
    assert "Traceback" not in p.stderr and made == []


# ---- resources in use -------------------------------------------------------------------------------------------
def _free_port(kind=socket.SOCK_STREAM):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_telemetry_port_in_use_is_one_line_naming_the_key_and_the_option(tmp_path):
    port = _free_port()
    holder = socket.socket()
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    holder.bind(("127.0.0.1", port))
    holder.listen()
    try:
        bad = _bad(tmp_path, f'[telemetry]\nlisten = "tcp/127.0.0.1:{port}"')
        p, made = _run_cli(["run", "--rig", bad, "--lockstep", "--duration", "1", "--quiet"], tmp_path)
        assert p.returncode == 2 and "Traceback" not in p.stderr and made == []
        assert p.stderr.splitlines() == [
            f"cdpr-rt run: telemetry: tcp/127.0.0.1:{port} is in use (another cdpr-rt run, service or Zenoh router "
            f"listens there): change [telemetry] listen in {bad} or pass --telemetry-port PORT"
        ]
        p, made = _run_cli(
            ["run", "--rig", SIM, "--lockstep", "--duration", "1", "--quiet", "--telemetry-port", port], tmp_path
        )
        assert p.returncode == 2 and made == []
        assert p.stderr.strip().endswith("choose another --telemetry-port") and len(p.stderr.splitlines()) == 1
    finally:
        holder.close()


def test_telemetry_start_failure_of_the_child_is_one_line():
    """Where the port is taken between the check and the start (a race), the child's error becomes one line."""
    from cdpr_rt.errors import TelemetryError
    from cdpr_rt.runtime.preflight import listen_remedy, telemetry_start_message

    exc = TelemetryError(
        "telemetry process failed to start: ZError: Can not create a new TCP listener bound "
        "to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use (os error 98) at "
        "tcp.rs:61.]"
    )
    exc.detail = "Traceback (most recent call last): ..."
    msg = telemetry_start_message(exc, ["tcp/127.0.0.1:7447"], listen_remedy("r.toml"))
    assert msg == (
        "telemetry: tcp/127.0.0.1:7447 is in use (another cdpr-rt run, service or Zenoh router listens "
        "there): change [telemetry] listen in r.toml or pass --telemetry-port PORT"
    )
    assert listen_remedy("r.toml", port_option=False) == "change [telemetry] listen in r.toml"  # the service
    other = telemetry_start_message(RuntimeError("telemetry process failed to start: ZError: bad\nTraceback"), None, "")
    assert other == "telemetry process failed to start: ZError: bad"


def test_vision_port_in_use_is_one_line_naming_the_key(tmp_path):
    port = _free_port(socket.SOCK_DGRAM)
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", port))
    try:
        bad = _bad(tmp_path, f"[vision]\nport = {port}")
        # a free telemetry port: the default one may be taken by any other run on this machine
        p, made = _run_cli(
            [
                "run",
                "--rig",
                bad,
                "--lockstep",
                "--duration",
                "1",
                "--quiet",
                "--telemetry-port",
                _free_port(socket.SOCK_STREAM),
            ],
            tmp_path,
        )
        assert p.returncode == 2 and made == [] and "Traceback" not in p.stderr
        assert p.stderr.splitlines() == [
            f"cdpr-rt run: vision: UDP port {port} on 127.0.0.1 is in use (another "
            f"cdpr-rt run?): change [vision] port in {bad} (0 picks a free port)"
        ]
    finally:
        holder.close()


def test_hub_socket_in_use_is_one_line_naming_the_option(tmp_path):
    from sim_bus.hub import Hub

    path = str(tmp_path / "hub.sock")
    hub = Hub(path, ["a:1000000"]).start()
    try:
        p = subprocess.run(
            [sys.executable, "-m", "sim_bus.hub", "--socket", path, "--bus", "a:1000000"],
            capture_output=True,
            text=True,
            timeout=60,
            cwd=ROOT,
        )
        assert p.returncode == 2
        assert p.stderr.splitlines() == [
            f"sim_bus hub: socket {path} is in use (another sim_bus hub listens on it): choose another --socket"
        ]
        p, _ = _run_cli(["sim-robot", "--rig", SIM, "--socket", path, "--mode", "realtime", "--host-hub"], tmp_path)
        assert p.returncode == 2 and "Traceback" not in p.stderr
        assert p.stderr.splitlines() == [
            f"cdpr-rt sim-robot: socket {path} is in use (another sim_bus hub listens on it): choose another --socket"
        ]
    finally:
        hub.stop()


# ---- errors in the stand-in processes ---------------------------------------------------------------------------
def test_sim_robot_refuses_a_bad_rig_in_one_line(tmp_path):
    bad = _bad(tmp_path, "[sim_robot]\nvision_nosie = 0.1")
    p, _ = _run_cli(["sim-robot", "--rig", bad, "--socket", tmp_path / "none.sock"], tmp_path)
    assert p.returncode == 2
    assert p.stderr.splitlines() == [
        f"cdpr-rt sim-robot: {bad}: [sim_robot] vision_nosie: unknown key; did you mean vision_noise?"
    ]


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "robot-in-hub"])
def test_a_child_that_refuses_its_rig_is_relayed_as_its_one_line_with_code_2(tmp_path, lockstep):
    """The parent checks the rig before starting a child; where a child still refuses it (here: the child is
    given another file than the parent checked), its one line comes back as the parent's error, code 2."""
    from cdpr_rt.errors import RigError
    from sim_bus.rig import SimRig

    good = load_rig(SIM)
    bad = _bad(tmp_path, "[plant]\nmas = 8.0")
    sim = SimRig(bad, good, lockstep=lockstep, workdir=tmp_path / "sim", robot_in_hub=not lockstep)
    try:
        with pytest.raises(RigError) as ei:
            sim.start_hub()
            sim.start_robot(_free_port(socket.SOCK_DGRAM))
            sim.wait_ready(timeout=60)
        assert ei.value.code == 2
        assert str(ei.value) == f"{bad}: [plant] mas: unknown key; did you mean mass?"
    finally:
        sim.stop()


def test_service_refuses_a_bad_rig_with_exit_2(tmp_path, caplog):
    from cdpr_rt.runtime import systemd as svc
    from cdpr_rt.runtime.service import make_runtime

    bad = _bad(tmp_path, "[safety]\nloadcel_timeout = 5")
    stop = threading.Event()
    with caplog.at_level("ERROR", logger="cdpr_rt.runtime.systemd"):
        rc = svc.run_service(bad, make_runtime, notifier=svc.Notifier(None), stop_event=stop)
    assert rc == svc.EXIT_CONFIG == 2
    msgs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(msgs) == 1 and "[safety] loadcel_timeout: unknown key; did you mean loadcell_timeout?" in msgs[0]
    assert "\n" not in msgs[0]


def test_a_telemetry_port_taken_after_the_check_is_still_one_line_and_exit_2(tmp_path, monkeypatch, capsys):
    """The race: the port is free at the check and taken when the telemetry child opens its session. The child's
    Zenoh error comes back as one line naming the endpoint and the option, exit 2, and everything is stopped."""
    import argparse

    from cdpr_rt.cli.run import cmd_run
    from cdpr_rt.runtime import runner

    port = _free_port()
    monkeypatch.setattr(runner, "check_ports", lambda *a, **k: None)  # the check saw it free
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    holder = socket.socket()
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    holder.bind(("127.0.0.1", port))
    holder.listen()
    args = argparse.Namespace(
        rig=str(SIM),
        duration=1.0,
        json=False,
        lockstep=True,
        realtime=False,
        ideal=True,
        sim=None,
        out=None,
        telemetry_port=port,
        quiet=True,
    )
    try:
        rc = cmd_run(args)
    finally:
        holder.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert (
        err[-1] == f"cdpr-rt run: telemetry: tcp/127.0.0.1:{port} is in use (another cdpr-rt run, service or "
        f"Zenoh router listens there): choose another --telemetry-port"
    )
    assert not any("Traceback" in line for line in err)


def test_service_refuses_a_telemetry_port_in_use_with_exit_2(tmp_path, caplog):
    from cdpr_rt.runtime import systemd as svc
    from cdpr_rt.runtime.service import make_runtime

    port = _free_port()
    holder = socket.socket()
    holder.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    holder.bind(("127.0.0.1", port))
    holder.listen()
    try:
        rig = _bad(tmp_path, f'[telemetry]\nlisten = "tcp/127.0.0.1:{port}"')
        with caplog.at_level("ERROR", logger="cdpr_rt.runtime.systemd"):
            rc = svc.run_service(rig, make_runtime, notifier=svc.Notifier(None), stop_event=threading.Event())
    finally:
        holder.close()
    assert rc == svc.EXIT_CONFIG
    msgs = [r.getMessage() for r in caplog.records if r.levelname == "ERROR"]
    assert len(msgs) == 1 and msgs[0].endswith(
        f"telemetry: tcp/127.0.0.1:{port} is in use (another cdpr-rt run, "
        f"service or Zenoh router listens there): change [telemetry] listen "
        f"in {rig}"
    )
