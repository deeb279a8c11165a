"""Bit-level timing of CAN frames: frame length in bits (with bit stuffing), duration, arbitration keys.

Classic CAN (ISO 11898-1), standard frame: SOF(1) ID(11) RTR(1) IDE(1) r0(1) DLC(4) DATA(8n) CRC(15) -- these
34 + 8n bits are subject to bit stuffing -- then CRC delimiter(1) ACK(2) EOF(7) and the 3-bit intermission: 47 + 8n
bits before stuffing. Extended frame: 54 + 8n stuffable bits, 67 + 8n in total.

Stuffing: after five equal consecutive bits the transmitter inserts one of the opposite polarity (which itself starts
a new run).  ``stuffing="exact"`` builds the real bit stream (including the CRC-15 over it) and counts the stuff
bits; ``"worst"`` uses the worst case floor((stuffable - 1) / 4) (55/95/135 bits for standard DLC 0/4/8);
``"none"`` counts no stuff bits.

CAN FD: arbitration phase SOF ID RRS IDE FDF res BRS at the nominal bitrate; ESI DLC DATA, the stuff count (4 bits),
CRC-17 (<= 16 data bytes) or CRC-21, its fixed stuff bits (6 or 7) and the CRC delimiter at the data bitrate when
BRS is set; ACK(2) EOF(7) intermission(3) at the nominal bitrate. Dynamic stuffing is exact from SOF to the end of
the data field (the CRC field of FD uses fixed stuff bits, so no CRC has to be computed). Approximation: the BRS and
CRC-delimiter bits, which change bitrate at their sample point, are counted entirely in the nominal / data phase.
"""

from __future__ import annotations

__all__ = [
    "frame_bits",
    "frame_bits_reference",
    "fd_frame_bits",
    "frame_duration",
    "worst_case_bits",
    "crc15",
    "stuff_count",
    "arbitration_key",
    "FD_LENGTHS",
    "fd_dlc_code",
    "ERROR_FRAME_BITS",
]

#: bits an error frame occupies: error flag (6) + superposed flags (up to 6) + delimiter (8) + intermission (3),
#: rounded to 20.
ERROR_FRAME_BITS = 20

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
_FD_CODE = {n: i for i, n in enumerate(FD_LENGTHS)}

_CRC15_POLY = 0x4599


def fd_dlc_code(length: int) -> int:
    """DLC code (0..15) of a CAN FD payload length; ValueError if the length is not a valid FD length."""
    try:
        return _FD_CODE[length]
    except KeyError:
        raise ValueError(f"invalid CAN FD data length {length}") from None


def _crc15_bitwise(value: int, nbits: int, crc: int = 0) -> int:
    for i in range(nbits - 1, -1, -1):
        bit = (value >> i) & 1
        nxt = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= _CRC15_POLY
    return crc


def _make_crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 7
        for _ in range(8):
            top = crc & 0x4000
            crc = (crc << 1) & 0x7FFF
            if top:
                crc ^= _CRC15_POLY
        table.append(crc)
    return table


_CRC_TABLE = _make_crc_table()


def crc15(value: int, nbits: int) -> int:
    """CAN CRC-15 (poly 0x4599, init 0) over the ``nbits`` low bits of ``value``, most significant bit first."""
    r = nbits & 7
    crc = _crc15_bitwise(value >> (nbits - r), r) if r else 0
    nbytes = nbits >> 3
    if nbytes:
        table = _CRC_TABLE
        for b in (value & ((1 << (nbits - r)) - 1)).to_bytes(nbytes, "big"):
            crc = ((crc << 8) & 0x7FFF) ^ table[((crc >> 7) ^ b) & 0xFF]
    return crc


# Stuffing as a finite state machine over the input bits. State s = last_bit * 6 + run (run 0..5, 0 = start of
# the stuffed region). One table per state and input byte (or 7-bit chunk): (stuff bits inserted, next state).
def _stuff_step(state: int, bit: int) -> tuple[int, int]:
    last, run = divmod(state, 6)
    if run and bit == last:
        run += 1
    else:
        last, run = bit, 1
    if run == 5:  # insert a stuff bit of opposite polarity; it starts a new run of length 1
        return 1, (1 - last) * 6 + 1
    return 0, last * 6 + run


def _make_stuff_table(bits: int = 8) -> list[list[tuple[int, int]]]:
    table = []
    for s in range(12):
        row = []
        for b in range(1 << bits):
            n, st = 0, s
            for i in range(bits - 1, -1, -1):
                k, st = _stuff_step(st, (b >> i) & 1)
                n += k
            row.append((n, st))
        table.append(row)
    return table


_STUFF_TABLE = _make_stuff_table()
_STUFF_TABLE7 = _make_stuff_table(7)  # 7-bit inputs: the low 7 bits of the CRC-15
_START = 0  # run 0: nothing seen yet


def stuff_count(value: int, nbits: int, state: int = _START) -> tuple[int, int]:
    """Number of stuff bits inserted into the ``nbits``-long bit stream ``value`` (MSB first), and the end state.

    ``state`` lets a stream be processed in segments (the state of the previous segment's end)."""
    n = 0
    r = nbits & 7
    if r:
        head = value >> (nbits - r)
        for i in range(r - 1, -1, -1):
            k, state = _stuff_step(state, (head >> i) & 1)
            n += k
    nbytes = nbits >> 3
    if nbytes:
        table = _STUFF_TABLE
        for b in (value & ((1 << (nbits - r)) - 1)).to_bytes(nbytes, "big"):
            k, state = table[state][b]
            n += k
    return n, state


def worst_case_bits(dlc: int, is_extended: bool = False) -> int:
    """Worst-case length in bits of a classic data frame with ``dlc`` data bytes (stuffing included)."""
    stuffable = (54 if is_extended else 34) + 8 * dlc
    return stuffable + 13 + (stuffable - 1) // 4


def _header(arbitration_id: int, is_extended: bool, rtr: int) -> tuple[int, int]:
    """SOF + arbitration field + IDE (+ r1) as (value, nbits); classic frame."""
    if is_extended:
        base = (arbitration_id >> 18) & 0x7FF
        ext = arbitration_id & 0x3FFFF
        # SOF(0) base(11) SRR(1) IDE(1) ext(18) RTR r1(0) r0(0)
        v = (((((base << 1) | 1) << 1 | 1) << 18 | ext) << 1 | rtr) << 2
        return v, 1 + 11 + 1 + 1 + 18 + 1 + 2
    # SOF(0) ID(11) RTR IDE(0) r0(0)
    return ((arbitration_id & 0x7FF) << 1 | rtr) << 2, 1 + 11 + 1 + 2


_heads: dict = {}  # (id, extended, dlc, remote) -> (CRC register, stuff bits, stuff state) after the DLC field


def frame_bits(
    arbitration_id: int,
    is_extended: bool,
    dlc: int,
    data: bytes = b"",
    is_remote: bool = False,
    stuffing: str = "exact",
) -> int:
    """Length in bits (intermission included) of a classic CAN data or remote frame.

    Exact stuffing runs the CRC-15 and the stuffing state machine over the bit stream: the part up to the DLC
    field is the same for every frame of an identifier and DLC (kept in ``_heads``), then a table step per data
    byte and two for the CRC. `frame_bits_reference` builds the whole stream as one integer instead;
    tests/test_sim_bus.py ties both to a bit-by-bit construction."""
    n = 0 if is_remote else len(data)
    if stuffing == "worst":
        return worst_case_bits(n, is_extended) if not is_remote else worst_case_bits(0, is_extended)
    base = (54 if is_extended else 34) + 8 * n + 13
    if stuffing == "none":
        return base
    key = (arbitration_id, is_extended, dlc, is_remote)
    head = _heads.get(key)
    if head is None:
        v, nb = _head_bits(arbitration_id, is_extended, dlc, is_remote)
        head = (_crc15_bitwise(v, nb), *stuff_count(v, nb))
        if len(_heads) >= 4096:
            _heads.clear()
        _heads[key] = head
    crc, k, state = head
    stuffed = k
    table = _STUFF_TABLE
    if n:
        ctab = _CRC_TABLE
        for b in data:
            crc = ((crc << 8) & 0x7FFF) ^ ctab[((crc >> 7) ^ b) & 0xFF]
            k, state = table[state][b]
            stuffed += k
    k, state = table[state][crc >> 7]
    stuffed += k
    return base + stuffed + _STUFF_TABLE7[state][crc & 0x7F][0]


def frame_bits_reference(arbitration_id: int, is_extended: bool, dlc: int, data: bytes = b"", is_remote=False) -> int:
    """`frame_bits` with exact stuffing, the whole stuffable stream built as one integer: header, DLC, data,
    then its CRC-15, and `stuff_count` over all of it."""
    n = 0 if is_remote else len(data)
    v, nb = _head_bits(arbitration_id, is_extended, dlc, is_remote)
    if n:
        v = (v << (8 * n)) | int.from_bytes(data, "big")
        nb += 8 * n
    v = (v << 15) | crc15(v, nb)
    nb += 15
    return (54 if is_extended else 34) + 8 * n + 13 + stuff_count(v, nb)[0]


def _head_bits(arbitration_id: int, is_extended: bool, dlc: int, is_remote: bool) -> tuple[int, int]:
    """SOF to the end of the DLC field of a classic frame as (value, nbits)."""
    v, nb = _header(arbitration_id, is_extended, 1 if is_remote else 0)
    return (v << 4) | (dlc & 0xF), nb + 4


def fd_frame_bits(
    arbitration_id: int,
    is_extended: bool,
    data: bytes,
    bitrate_switch: bool = True,
    error_state_indicator: bool = False,
    stuffing: str = "exact",
) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD frame. Without BRS all bits are nominal: (total, 0)."""
    n = len(data)
    code = fd_dlc_code(n)
    brs = 1 if bitrate_switch else 0
    if is_extended:
        base = (arbitration_id >> 18) & 0x7FF
        ext = arbitration_id & 0x3FFFF
        # SOF base SRR IDE ext RRS FDF res BRS
        hv = ((((((base << 1) | 1) << 1 | 1) << 18 | ext) << 1 | 0) << 1 | 1) << 2 | brs
        hn = 1 + 11 + 1 + 1 + 18 + 1 + 1 + 1 + 1
    else:
        # SOF ID RRS IDE FDF res BRS
        hv = (((arbitration_id & 0x7FF) << 2 | 0) << 1 | 1) << 2 | brs
        hn = 1 + 11 + 1 + 1 + 1 + 1 + 1
    dv = (1 if error_state_indicator else 0) << 4 | code
    dn = 5
    if n:
        dv = (dv << (8 * n)) | int.from_bytes(data, "big")
        dn += 8 * n
    crc_len = 17 if n <= 16 else 21
    crc_field = 4 + crc_len + (6 if n <= 16 else 7) + 1  # stuff count, CRC, fixed stuff bits, CRC delimiter
    if stuffing == "worst":
        total_dyn = hn + dn
        s_all = (total_dyn - 1) // 4
        s_head = (hn - 1) // 4
        s_head, s_data = s_head, s_all - s_head
    elif stuffing == "none":
        s_head = s_data = 0
    else:
        s_head, st = stuff_count(hv, hn)
        s_data, _ = stuff_count(dv, dn, st)
    tail = 2 + 7 + 3  # ACK + ACK delimiter, EOF, intermission
    nominal = hn + s_head + tail
    fast = dn + s_data + crc_field
    if brs:
        return nominal, fast
    return nominal + fast, 0


def frame_duration(
    arbitration_id: int,
    is_extended: bool,
    dlc: int,
    data: bytes,
    *,
    is_remote: bool = False,
    is_fd: bool = False,
    bitrate_switch: bool = False,
    error_state_indicator: bool = False,
    bitrate: int = 500_000,
    data_bitrate: int | None = None,
    stuffing: str = "exact",
) -> tuple[float, int]:
    """(duration in seconds, bits on the wire) of one frame."""
    if is_fd:
        nom, fast = fd_frame_bits(arbitration_id, is_extended, data, bitrate_switch, error_state_indicator, stuffing)
        return nom / bitrate + (fast / (data_bitrate or bitrate) if fast else 0.0), nom + fast
    bits = frame_bits(arbitration_id, is_extended, dlc, data, is_remote, stuffing)
    return bits / bitrate, bits


def arbitration_key(arbitration_id: int, is_extended: bool, is_remote: bool = False) -> int:
    """Integer that orders frames as CAN arbitration does: the smaller key wins.

    Compared bit by bit: the 11-bit base identifier; then RTR (standard) / SRR=1 (extended); then IDE (0 standard,
    1 extended); then the 18-bit identifier extension and the RTR bit of extended frames. So a standard data frame
    beats the standard remote frame and every extended frame with the same base identifier."""
    if is_extended:
        base = (arbitration_id >> 18) & 0x7FF
        return (base << 21) | (1 << 20) | (1 << 19) | ((arbitration_id & 0x3FFFF) << 1) | (1 if is_remote else 0)
    return ((arbitration_id & 0x7FF) << 21) | ((1 if is_remote else 0) << 20)
