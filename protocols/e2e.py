"""End-to-end protection of CAN frames, in the spirit of AUTOSAR E2E profiles 1/2.

CRC-8/AUTOSAR (polynomial 0x2F, init 0xFF, final XOR 0xFF): AUTOSAR's
Crc_CalculateCRC8H2F, the CRC of E2E profile 2, so ECUs and bus tools already have it.
We chose it over profile 1's SAE J1850 polynomial 0x1D because on our frames (16-bit
data id + 7 data bytes + the CRC byte) 0x2F keeps Hamming distance 4, so every 1-, 2-
and 3-bit error is detected, while 0x1D misses some 3-bit errors (tests/test_can.py
checks both claims exhaustively).
The data id (the frame's CAN id) is mixed into the CRC, so a frame whose id was
corrupted into another valid id still fails its check.

The alive counter (4 bits, +1 mod 16 per transmission of an id) lets the receiver
see repeated, stale and lost frames.
"""

from __future__ import annotations

from dataclasses import dataclass

from fastcrc.crc8 import autosar as _crc8_autosar

# The parameters fastcrc implements as crc8.autosar (tests/test_can.py checks them bitwise).
CRC8_POLY = 0x2F
CRC8_INIT = 0xFF
CRC8_XOR_OUT = 0xFF
COUNTER_MODULUS = 16
# A jump of more than this many counts is taken as "behind", not "lost frames".
MAX_COUNTER_JUMP = 7
# A sender that restarted counts from anywhere: after this many rejected frames in a
# row whose own counters advance by one, follow the new sequence. Replays (the same or
# unrelated old counters) never form such a run.
RESYNC_AFTER_REJECTIONS = 3


def crc8_autosar(data: bytes) -> int:
    """CRC-8/AUTOSAR of `data` (check value 0xDF over b"123456789")."""
    return _crc8_autosar(data)


def frame_crc(data_id: int, payload: bytes) -> int:
    """CRC of byte 0 of a frame: over the data id (little endian) and bytes 1..7."""
    return crc8_autosar(bytes((data_id & 0xFF, (data_id >> 8) & 0xFF)) + payload[1:])


@dataclass
class CounterCheck:
    """Receiver state of one sender's rolling counter: a CAN frame id's alive counter
    (modulus 16) or a MAVLink peer's packet sequence (modulus 256, max_jump 128)."""

    last: int | None = None
    run_last: int | None = None  # counter of the latest rejected frame
    run_length: int = 0  # rejected frames in a row, each one count after the previous
    modulus: int = COUNTER_MODULUS
    max_jump: int = MAX_COUNTER_JUMP

    def check(self, counter: int) -> tuple[str | None, int]:
        """(rejection reason or None, frames lost before this one)."""
        if self.last is None:
            self.last = counter
            return None, 0
        delta = (counter - self.last) % self.modulus
        if 1 <= delta <= self.max_jump:
            self.last = counter
            self.run_length = 0
            return None, delta - 1
        if self.run_last is not None and self.run_length and (counter - self.run_last) % self.modulus == 1:
            self.run_length += 1
        else:
            self.run_length = 1
        self.run_last = counter
        if self.run_length >= RESYNC_AFTER_REJECTIONS:
            self.last = counter
            self.run_length = 0
            return None, 0
        return ("repeated_counter" if delta == 0 else "stale_counter"), 0
