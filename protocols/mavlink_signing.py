"""MAVLink 2 message signing: key loading and verification with replay protection.

Outgoing packets are signed by pymavlink itself (`MAVLink.signing`). Incoming ones are
verified here rather than by pymavlink, whose check records a stream's timestamp before
it has verified the signature, so one forged packet with a far-future timestamp would
lock the real sender out.

Keys never come from the command line (it is visible in `ps`): from a file, or the
environment variable HIL_MAVLINK_KEY. Either holds 64 hex digits (the 32-byte key) or a
passphrase, which becomes sha256(passphrase) as in MAVProxy's `signing setup`.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import time
from dataclasses import dataclass, field
from pathlib import Path

KEY_ENV = "HIL_MAVLINK_KEY"
SIGNED_FLAG = 0x01
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
MAVLINK_EPOCH_S = 1420070400  # 2015-01-01T00:00:00Z
NEW_STREAM_WINDOW = 60 * 100_000  # one minute in 10-us units, as the MAVLink spec suggests


class SigningKeyError(ValueError):
    pass


def key_from_text(text: str) -> bytes:
    text = text.strip()
    if not text:
        raise SigningKeyError("signing key is empty")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def load_key(path: str | Path | None = None, env: dict[str, str] | None = None) -> bytes | None:
    """The signing key from `path` if given, else from $HIL_MAVLINK_KEY, else None."""
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise SigningKeyError(f"cannot read signing key file {p}: {exc.strerror}") from None
        if p.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            # Readable by others is a leaked key; refuse rather than warn into a log.
            raise SigningKeyError(f"signing key file {p} is accessible by group/others; chmod 600 it")
        return key_from_text(text)
    value = (os.environ if env is None else env).get(KEY_ENV)
    return None if value is None else key_from_text(value)


def signing_timestamp_now() -> int:
    """MAVLink signing time: 10-us units since 2015-01-01 UTC."""
    return int((time.time() - MAVLINK_EPOCH_S) * 100_000)


@dataclass
class SignatureVerifier:
    key: bytes
    require_signed: bool = True
    stream_timestamps: dict[tuple[int, int, int], int] = field(default_factory=dict)

    def check(self, packet: bytes) -> str | None:
        """None if acceptable, else "unsigned", "bad_signature" or "replay"."""
        signed = len(packet) > 10 and packet[0] == 0xFD and packet[2] & SIGNED_FLAG
        if not signed:
            return "unsigned" if self.require_signed else None
        expected = hashlib.sha256(self.key + packet[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, packet[-6:]):
            return "bad_signature"
        link_id = packet[-SIGNATURE_LEN]
        timestamp = int.from_bytes(packet[-12:-6], "little")
        stream = (link_id, packet[5], packet[6])  # link id, system id, component id
        last = self.stream_timestamps.get(stream)
        if last is None:
            if timestamp + NEW_STREAM_WINDOW < signing_timestamp_now():
                return "replay"  # a new stream must be recent, or old captures would replay
        elif timestamp <= last:
            return "replay"
        self.stream_timestamps[stream] = timestamp
        return None
