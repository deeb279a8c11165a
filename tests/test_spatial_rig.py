"""The 8-cable spatial rig (config/sim_spatial8.toml: eight CiA 402 axes on four drive buses, two load-cell DBC
messages, a 6-DOF vision feed) on the simulated CAN bus, in lockstep with the simulated robot (child processes of
the harness, stopped by PID): the closed loop against the offline simulation of the same rig, the non-ideal
sensors, the recorded 3-D scene, and the supervisor's attitude limit tripping on a tilted platform.

A spatial lockstep second costs several times a planar one in wall time, so the runs are short:
TRAJ s of trajectory after the arming, the error compared over [W0, TRAJ] s of trajectory time (the convergence
from q0 onto the circle included, which both runs share). The rig's own 10-30 s figures are the note's
(docs/architecture.md, "Spatial rig"), measured with `cdpr-rt run --rig config/sim_spatial8.toml --lockstep`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from cdpr_rt.config import load_rig
from cdpr_rt.runtime.loop import Runtime
from cdpr_rt.sim.offline import run_scenario
from cdpr_rt.telemetry.decode import parse_schema
from cdpr_rt.telemetry.recorder import McapRecorder
from cdpr_rt.telemetry.scene import BODY, SceneBuilder, quaternion
from cdpr_rt.telemetry.schema import build_schema
from sim_bus.rig import simulated_rig
from tests.conftest import CONFIG
from tests.lockstep_rig import run_fault

SPATIAL = CONFIG / "sim_spatial8.toml"
TRAJ = 4.0  # s of trajectory per run
W0 = 1.0  # s: the error window is [W0, TRAJ] of trajectory time
# N m: an external moment the outer loop's orientation gains yield to, turning the platform by 0.1 rad in about
# 0.2 s, with spatial8.toml's soft angle gains (kp 2, kd 3; SOFT_ANGLES below). sim_spatial8's tuned angle gains
# (kp 20, kd 20) keep the platform inside the 0.1 rad limit against it (the same push trips nothing).
PUSH_MOMENT = 3.0


def soft_angles(rig):
    """The controller's angle gains set back to spatial8.toml's (kp 2, kd 3): the platform yields to a push."""
    rig.control["outer"]["kp"] = np.array(rig.control["outer"]["kp"], float)
    rig.control["outer"]["kd"] = np.array(rig.control["outer"]["kd"], float)
    rig.control["outer"]["kp"][3:] = 2.0
    rig.control["outer"]["kd"][3:] = 3.0


pytestmark = pytest.mark.slow


def spatial_run(tmp_path, *, ideal: bool, duration: float = TRAJ):
    """One lockstep run of ``duration`` s of trajectory on sim_spatial8 (no telemetry process): the result, the
    decimated series, every cycle's telemetry record and the runtime."""
    rig = load_rig(SPATIAL)
    rig.raw.pop("telemetry", None)
    with simulated_rig(SPATIAL, rig, make_runtime=Runtime, lockstep=True, ideal=ideal, workdir=tmp_path) as (rt, _):
        res = rt.run(duration)
    return res, rt.series, rt.ring.pop_batch(), rt


def rms(t, e, a, b):
    m = (np.asarray(t) >= a) & (np.asarray(t) <= b)
    assert m.sum() > 10, (a, b)
    return float(np.sqrt(np.mean(np.asarray(e)[m] ** 2)))


@pytest.fixture(scope="module")
def ideal_run(tmp_path_factory):
    return spatial_run(tmp_path_factory.mktemp("spatial_ideal"), ideal=True)


def test_lockstep_ideal_matches_the_offline_simulation_of_the_same_rig(ideal_run):
    """Ideal sensors: the HIL run's rms error over [W0, TRAJ] s of trajectory is within 10 % of the offline
    simulation's (same rig file, same gains, the plant clock started when the rig's trajectory started, so the
    disturbance has the same phase); no fault, every cable in tension, the vision feed fused throughout."""
    res, s, _, _ = ideal_run
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    hil = rms(s["t"], s["e_norm"], W0, TRAJ)
    off = run_scenario(load_rig(SPATIAL), "nominal", TRAJ, plant_t0=res["run_t0"], window=(W0, TRAJ))["metrics"]
    assert off["infeasible_cycles"] == 0
    assert hil == pytest.approx(off["rms_e_window"], rel=0.10), (hil, off["rms_e_window"])
    t_min = load_rig(SPATIAL).tension["t_min"]
    assert res["tau_min"] > t_min - 5.0, res["tau_min"]
    assert res["counters"]["vision"]["accepted"] > 0.9 * 200 * TRAJ  # 200 Hz, every frame fused
    # the orientation stays level: |phi|, |theta|, |psi| of the estimated pose within a few mrad
    run = s["t"] >= W0
    assert np.abs(s["q"][run, 3:]).max() < 0.02, np.abs(s["q"][run, 3:]).max(axis=0)


def test_lockstep_with_the_rigs_own_sensor_noise_and_offsets_runs_without_fault_every_cable_taut(tmp_path):
    """The rig's own sensors (vision noise and latency, load-cell noise and zero errors, the true plant's
    parameters off the model): no fault, every measured cable tension above t_min - 5 N, the error converging
    from q0 onto the circle, every vision frame fused. (The rms error against the offline run is the 30 s
    measurement of docs/architecture.md, "Spatial rig": over these first seconds the convergence dominates.)"""
    res, s, _, rt = spatial_run(tmp_path, ideal=False)
    assert res["faults"] == [] and res["state"] == "stopped", res["faults"]
    t_min = rt.rig.tension["t_min"]
    assert res["tau_min"] > t_min - 5.0, res["tau_min"]
    first, last = rms(s["t"], s["e_norm"], 0.0, 1.0), rms(s["t"], s["e_norm"], TRAJ - 1.0, TRAJ)
    assert last < 0.8 * first, (first, last)
    assert rt.estimator.singular == 0 and rt.estimator.rejected == 0
    c = rt.mailbox.counters
    assert c["jump"] == 0 and c["out_of_bounds"] == 0 and c["accepted"] > 0.9 * 200 * TRAJ, c


def read_mcap(path):
    topics = {}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            topics.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
    return topics


def test_recorded_scene_of_a_spatial_run_has_one_3d_cable_entity_per_cable(ideal_run, tmp_path):
    """The run's telemetry records through the MCAP recorder with the rig's scene: every SceneUpdate has eight
    cable entities (cable_0 .. cable_7) from the anchor to the attachment point in 3-D at the recorded pose,
    the body outline through the eight attachment points, and the transform's rotation the pose's ZYX one."""
    res, _, samples, rt = ideal_run
    rig = rt.rig
    g = rig.geometry
    assert g.n == 8 and g.dof == 6
    schema = parse_schema(build_schema(rt.ring.dtype, rig.name))
    out = tmp_path / "spatial.mcap"
    rec = McapRecorder(out, rig.name, SceneBuilder(g, rig.tension["t_min"], rig.tension["t_max"]))
    rec.set_schema(schema)
    for i, r in enumerate(samples):
        rec.write_state(schema, i, r, int(1e9) + i)
    rec.close({"samples": len(samples)})
    topics = read_mcap(out)
    states = topics[f"cdpr/{rig.name}/state"]
    scenes = topics[f"cdpr/{rig.name}/scene"]
    tfs = topics[f"cdpr/{rig.name}/tf"]
    assert len(states) == len(samples) == res["cycles"]
    # 20 Hz of sample time: a scene per 50 ms of the run
    assert len(scenes) == len(tfs) == pytest.approx(len(samples) * rt.T / 0.05, abs=1)
    by_time = {lt: m for lt, m in states}
    xy0 = np.array(by_time[scenes[0][0]]["q"][:2])
    moved = 0.0
    for (lt, sc), (_, tf) in zip(scenes, tfs):
        d = by_time[lt]
        q = np.array(d["q"])
        cables = [e for e in sc["entities"] if e["id"].startswith("cable_")]
        assert [e["id"] for e in cables] == [f"cable_{i}" for i in range(8)]
        Bw, _ = g.attachments_world(q)
        for i, e in enumerate(cables):
            (line,) = e["lines"]
            a, b = line["points"]
            assert [a["x"], a["y"], a["z"]] == pytest.approx(g.A[i].tolist(), abs=1e-12)
            assert [b["x"], b["y"], b["z"]] == pytest.approx(Bw[i].tolist(), abs=1e-12)
            assert float(e["metadata"][0]["value"]) == pytest.approx(d["tau_meas"][i])
        (body,) = [e for e in sc["entities"] if e["id"] == BODY]
        assert len(body["lines"][0]["points"]) == 8
        assert tf["translation"] == pytest.approx(dict(zip("xyz", q[:3].tolist())))
        assert tf["rotation"] == pytest.approx(quaternion(g, q))
        moved = max(moved, float(np.linalg.norm(q[:2] - xy0)))
    assert moved > 0.1  # the scenes follow the platform round the circle


@pytest.mark.parametrize("axis", (3, 5), ids=("roll", "yaw"))
def test_a_tilted_or_turned_platform_trips_the_attitude_limit_in_lockstep(axis, tmp_path):
    """A push of the simulated robot (an external moment about x, or about z) turns the platform; the estimated
    pose crosses [safety] max_tilt (roll) or max_yaw (yaw) and the supervisor faults "attitude", its reason
    naming the angle and the limit, before any other trigger; the safe sequence follows."""
    limit = 0.1
    moment = [0.0] * 6
    moment[axis] = PUSH_MOMENT
    run = run_fault(
        tmp_path,
        path=SPATIAL,
        inject=[(1.2, "push", {"force": moment, "duration": 1.0})],
        duration=3.0,
        safety={"max_tilt": limit, "max_yaw": limit},
        mutate=soft_angles,
    )
    assert run.trigger == "attitude", run.result["faults"]
    reason = run.fault["reason"]
    if axis == 3:
        assert "tilted" in reason and f"limit max_tilt {limit:.3f} rad" in reason, reason
    else:
        assert "about z (yaw psi)" in reason and f"limit max_yaw {limit:.3f} rad" in reason, reason
    # the fault came when the estimated angle crossed the limit: the last running samples are just inside it
    s = run.samples
    running = s["state"] == 2
    ang = np.abs(s["q"][running, axis])
    assert 0.8 * limit < ang.max() <= limit * 1.05, ang.max()
    run.assert_safe_end()
