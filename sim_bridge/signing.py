"""MAVLink 2 message signing for the vehicle: the shared key, and checks of received signatures.

The key format is the agent's (`hett_uav.wire.parse_signing_key`) so one key file serves
both sides: 64 hex digits are the 32-byte key itself; any other text is a passphrase whose SHA-256 is
the key, which is what MAVProxy's `signing key <passphrase>` does. The key comes from a file
(`--signing-key-file`) or the `HETT_UAV_SIGNING_KEY` environment variable, never from the command line.

Received signatures are checked here rather than by pymavlink's parser, for two reasons: the
replay table must be shared by every peer and link of the vehicle (pymavlink keeps one per parser, so
a message replayed from another UDP port would pass as a "new stream"), and a stream's timestamp
must only move after its signature has been verified (pymavlink records it before, so one forged
packet with a huge timestamp would lock the owner out). Rules (MAVLink 2 signing spec): a stream is
(link_id, sysid, compid); its timestamps must strictly increase; a new stream is accepted when its
timestamp is at most one minute behind the vehicle's own signing clock.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time

from hett_uav.wire import SIGNING_ENV, SigningKeyError, load_signing_key, parse_signing_key  # noqa: F401 (re-exported)

SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
EPOCH_2015_S = 1420070400
NEW_STREAM_MAX_BEHIND = 60 * 100_000  # one minute in 10 us units
MAX_STREAMS = 1024


def timestamp_now() -> int:
    """The signing clock: 10 us units since 2015-01-01 UTC (wall time; never sim time)."""
    return int((max(time.time(), EPOCH_2015_S) - EPOCH_2015_S) * 100_000)


def is_signed(msg) -> bool:
    """True if a received message carries a signature block (whether or not it is valid)."""
    return bool(msg._header.incompat_flags & IFLAG_SIGNED) and len(msg._msgbuf) > SIGNATURE_LEN


class SignatureChecker:
    """Verifies received signatures against one key, with a replay table shared by all links."""

    def __init__(self, key: bytes):
        if len(key) != 32:
            raise SigningKeyError(f"a MAVLink 2 signing key is 32 bytes, got {len(key)}")
        self.key = key
        self.timestamp = timestamp_now()
        self._streams: dict[tuple[int, int, int], int] = {}

    def check(self, msg) -> str | None:
        """None if `msg` is validly signed and fresh, else why not ("unsigned", "bad signature", "replay")."""
        if not is_signed(msg):
            return "unsigned"
        buf = bytes(msg._msgbuf)
        link_id = buf[-13]
        tlow, thigh = struct.unpack("<IH", buf[-12:-6])
        ts = tlow | (thigh << 32)
        digest = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, buf[-6:]):
            return "bad signature"
        stream = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._streams.get(stream)
        self.timestamp = max(self.timestamp, timestamp_now())
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_MAX_BEHIND < self.timestamp:
            return "replay"
        elif len(self._streams) >= MAX_STREAMS:
            self._streams.pop(next(iter(self._streams)))
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


def sign_outgoing(mav, key: bytes, link_id: int) -> None:
    """Make a pymavlink encoder sign everything it sends with `key`."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = timestamp_now()
