"""Load-cell signals as the DBC says: factor, offset, signedness and byte order from the file, or refused at load.

``tests/data/loadcells_scaled.dbc`` has signed and unsigned 8/16/32-bit signals with non-trivial factors and
offsets (a negative factor among them), one little-endian and one big-endian message.  Random payloads decoded by
:class:`drivers.loadcell.LoadCells` must agree with cantools' own ``decode_message``; the emulated amplifier
(:class:`sim_bus.devices.LoadCellAmp`) must encode the inverse.
"""

from __future__ import annotations

import random
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from cdpr_rt.errors import ConfigError
from drivers.loadcell import LoadCells, compile_layout
from sim_bus.devices import LoadCellAmp

DBC = Path(__file__).parent / "data" / "loadcells_scaled.dbc"
MESSAGES = ["CellsLE", "CellsBE"]
N_CELLS = 8
CELLS = [("CellsLE", "ABCED"), ("CellsBE", "FGH")]  # cells in byte order, message by message


def rig(dbc=DBC, messages=MESSAGES, gain=None, offset=None, n=N_CELLS) -> dict:
    return {
        "can": {
            "loadcells": {
                "bus": "sensors",
                "dbc": str(dbc),
                "message": list(messages),
                "gain": [1.0] * n if gain is None else gain,
                "offset": [0.0] * n if offset is None else offset,
            }
        }
    }


def frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def saturated_raw(sig: cantools.database.Signal, raw: int) -> bool:
    lo = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    return raw == hi or (sig.is_signed and raw == lo)


@pytest.mark.parametrize(
    "gain, offset",
    [
        ([1.0] * N_CELLS, [0.0] * N_CELLS),  # tension is the DBC's physical value itself
        ([0.5, 2.0, -1.5, 0.01, 3.0, 1.25, 0.2, 7.0], [1.5, -3.0, 0.0, 10.0, -0.25, 2.0, 0.5, -8.0]),
    ],
)
def test_random_frames_decode_as_cantools(gain, offset):
    """Random load-cell frames decoded by cdpr-rt and by cantools agree (scale, offset, signed, both byte orders).

    Tolerance: cdpr-rt folds the rig calibration into the DBC's factor and offset, ``(gain*scale)*raw +
    (gain*dbc_offset + offset)``, one multiply-add per cell, where the reference computes ``gain*(raw*scale +
    dbc_offset) + offset``: the same real number through differently ordered float operations, so the two differ
    by a few ulps of the largest term (|raw*scale| up to 4.3e6 here); rtol 1e-12 and atol 1e-9 bound that and
    still catch any error of one count (the smallest factor is 0.001)."""
    db = cantools.database.load_file(str(DBC))
    lc = LoadCells(rig(gain=gain, offset=offset))
    assert lc.signal_names == ["A", "B", "C", "E", "D", "F", "G", "H"]
    rng = random.Random(20261217)
    first = {"CellsLE": 0, "CellsBE": 5}
    checked = saturated = 0
    for k in range(3000):
        for name in MESSAGES:
            m = db.get_message_by_name(name)
            data = bytes(rng.getrandbits(8) for _ in range(m.length))
            t = float(2 * k + (name == "CellsBE"))
            assert lc.handle("sensors", frame(m.frame_id, data), t)
            phys = db.decode_message(m.frame_id, data)
            raws = db.decode_message(m.frame_id, data, scaling=False)
            for j, sig_name in enumerate(lc.signal_names[first[name] : first[name] + len(m.signals)]):
                i = first[name] + j
                sig = m.get_signal_by_name(sig_name)
                if saturated_raw(sig, raws[sig_name]):
                    saturated += 1
                    assert lc.last_rx[i] < t  # an over-range count is not a reading
                    continue
                assert lc.last_rx[i] == t and lc.raw[i] == raws[sig_name]
                ref = gain[i] * phys[sig_name] + offset[i]
                assert lc.tension[i] == pytest.approx(ref, rel=1e-12, abs=1e-9), (name, sig_name, data.hex())
                checked += 1
    assert checked > 0.98 * 3000 * N_CELLS and lc.counters["saturated"] == saturated > 0
    assert lc.counters["rx"] == 6000


def test_factor_and_offset_are_not_ignored():
    """The issue's own case: a raw 2200 with factor 0.05 and offset -10 reads 100 N, not 2200."""
    lc = LoadCells(rig())
    data = (2200).to_bytes(2, "little") + bytes(6)
    lc.handle("sensors", frame(0x60, data), 1.0)
    assert lc.tension[0] == pytest.approx(100.0) and lc.raw[0] == 2200
    lc.handle("sensors", frame(0x61, (2200).to_bytes(2, "big") + bytes(6)), 2.0)
    assert lc.tension[5] == pytest.approx(100.0)
    assert lc.units[0] == "N" and lc.units[3] == "count"


def test_range_max_uses_the_dbc_scaling():
    lc = LoadCells(rig())
    # A: 0.05*32766 - 10; B: 0.01*65534; C: 0.5*126 + 2 = 65 (the lowest top); D: -0.1*-32767 + 5
    assert lc.range_max == pytest.approx(65.0)


def test_amplifier_encodes_with_the_dbc_scaling_round_trip():
    """sim_bus's amplifier encodes raw = round(((tension - offset)/gain - dbc_offset)/factor): cdpr-rt and cantools
    read back the tension to within half a count."""
    gain = [0.5, 2.0, -1.5, 0.01, 3.0, 1.25, 0.2, 7.0]
    offset = [1.5, -3.0, 0.0, 10.0, -0.25, 2.0, 0.5, -8.0]
    lc = LoadCells(rig(gain=gain, offset=offset))
    amp = LoadCellAmp(str(DBC), MESSAGES, offset, gain)
    db = cantools.database.load_file(str(DBC))
    scale = np.array([db.get_message_by_name(m).get_signal_by_name(s).scale for m, sigs in CELLS for s in sigs])
    half_count = np.abs(np.array(gain) * scale) / 2
    rng = np.random.default_rng(5)
    for _ in range(200):
        # inside every cell's range: C (0.5/count, int8) is the narrowest, -62..65.5 before gain and offset
        phys = rng.uniform(-50.0, 50.0, N_CELLS)
        phys[[1, 3, 6]] = np.abs(phys[[1, 3, 6]])  # unsigned B, E; G's offset -100 covers [-100, ...)
        tension = np.array(gain) * phys + np.array(offset)
        amp.set_tension(tension)
        frames = amp.frames()
        assert [f.arbitration_id for f in frames] == [0x60, 0x61]
        for f in frames:
            assert lc.handle("sensors", f, 1.0)
        assert amp.saturated == 0 and lc.counters["saturated"] == 0
        assert np.all(np.abs(lc.tension - tension) <= half_count + 1e-9)
        ref = {**db.decode_message(0x60, frames[0].data), **db.decode_message(0x61, frames[1].data)}
        ref_t = [gain[i] * ref[s] + offset[i] for i, s in enumerate(lc.signal_names)]
        assert np.allclose(lc.tension, ref_t, rtol=1e-12, atol=1e-9)


DBC_HEAD = 'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: AMP CTRL\n\n'


def write(tmp_path, body: str) -> Path:
    p = tmp_path / "lc.dbc"
    p.write_text(DBC_HEAD + body)
    return p


@pytest.mark.parametrize(
    "body, signal, why",
    [
        (
            'BO_ 80 LC: 8 AMP\n SG_ Mux M : 0|8@1+ (1,0) [0|1] "" CTRL\n'
            ' SG_ CellA m0 : 8|16@1- (1,0) [0|0] "N" CTRL\n SG_ CellB m1 : 8|16@1- (1,0) [0|0] "N" CTRL\n',
            "Mux",
            "multiplexer",
        ),
        (
            'BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|16@1- (1,0) [0|0] "N" CTRL\n SG_ Cell2 : 20|16@1- (1,0) [0|0] "N" CTRL\n',
            "Cell2",
            "byte boundary",
        ),
        ('BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|12@1- (1,0) [0|0] "N" CTRL\n', "Cell1", "12 bits"),
        ('BO_ 80 LC: 8 AMP\n SG_ Cell1 : 3|16@0- (1,0) [0|0] "N" CTRL\n', "Cell1", "byte boundary"),
        (
            'BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|16@1- (1,0) [0|0] "N" CTRL\n SG_ Cell2 : 23|16@0- (1,0) [0|0] "N" CTRL\n',
            "Cell2",
            "one byte order per message",
        ),
        (
            'BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|32@1- (1,0) [0|0] "N" CTRL\n\nSIG_VALTYPE_ 80 Cell1 : 1;\n',
            "Cell1",
            "float",
        ),
        (
            'BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|16@1- (1,0) [0|0] "N" CTRL\n\nVAL_ 80 Cell1 0 "zero" 1 "one" ;\n',
            "Cell1",
            "value table",
        ),
        ('BO_ 80 LC: 8 AMP\n SG_ Cell1 : 0|16@1- (0,1) [0|0] "N" CTRL\n', "Cell1", "non-zero factor"),
    ],
)
def test_a_signal_the_decoder_cannot_honour_is_refused_at_load(tmp_path, body, signal, why):
    path = write(tmp_path, body)
    cantools.database.load_file(str(path))  # a valid DBC: cantools reads it; cdpr-rt refuses the signal
    with pytest.raises(ConfigError, match=f"message LC, signal {signal}: .*{why}") as exc:
        LoadCells(rig(dbc=path, messages=["LC"], n=2))
    assert exc.value.key == "can.loadcells.dbc"
    with pytest.raises(ConfigError, match=f"signal {signal}"):
        compile_layout(path, ["LC"])  # the bus budget's path refuses it too
    with pytest.raises(ValueError):
        LoadCellAmp(str(path), ["LC"], [0.0] * 2, [1.0] * 2)
