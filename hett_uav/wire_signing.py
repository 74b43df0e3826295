"""MAVLink 2 signature verification shared by the agent (`hett_uav.onboard.link`) and the vehicle
(`sim_bridge.signing`): one implementation, so both ends follow the same rules.

Rules (MAVLink 2 message signing): a stream is (link_id, sysid, compid); within a stream timestamps
must strictly increase; a stream not seen before is accepted when its timestamp is at most one minute
behind our own signing clock. The order matters: the signature is verified *before* anything is
recorded, so a packet signed with a wrong key (for example one claiming the vehicle's ids and the
largest timestamp, 2^48 - 1) changes nothing. pymavlink's `MAVLink.check_signature` stores the
stream's timestamp first; one such forged packet then makes every genuine packet a "replay".
`install_verifier` replaces that method on a pymavlink parser.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time
from collections.abc import Callable

from hett_uav.wire import SigningKeyError

SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
IFLAG_SIGNED = 0x01
EPOCH_2015_S = 1420070400
NEW_STREAM_MAX_BEHIND = 60 * 100_000  # one minute in 10 us units
MAX_STREAMS = 1024
MAX_TIMESTAMP = (1 << 48) - 1


def timestamp_now() -> int:
    """The signing clock: 10 us units since 2015-01-01 UTC (wall time; never sim time)."""
    return int((max(time.time(), EPOCH_2015_S) - EPOCH_2015_S) * 100_000)


def is_signed(msg) -> bool:
    """True if a received pymavlink message carries a signature block (valid or not)."""
    return bool(msg._header.incompat_flags & IFLAG_SIGNED) and len(msg._msgbuf) > SIGNATURE_LEN


class SignatureVerifier:
    """Verifies received MAVLink 2 signatures against one key, with a bounded replay table.

    `timestamp` is our signing clock: the max of the wall clock and every *verified* timestamp (what a
    sender should sign with next). The stream table holds at most `max_streams` entries; only packets
    with a valid signature ever add one, so only holders of the key can fill it."""

    def __init__(self, key: bytes, max_streams: int = MAX_STREAMS, clock: Callable[[], int] = timestamp_now):
        if len(key) != 32:
            raise SigningKeyError(f"a MAVLink 2 signing key is 32 bytes, got {len(key)}")
        self.key = bytes(key)
        self.max_streams = max_streams
        self._clock = clock
        self.timestamp = clock()
        self._streams: dict[tuple[int, int, int], int] = {}
        self.rejects: dict[str, int] = {"bad signature": 0, "replay": 0, "unsigned": 0}

    @property
    def streams(self) -> int:
        return len(self._streams)

    def verify(self, buf: bytes | bytearray, sysid: int, compid: int, commit: bool = True) -> str | None:
        """None if the signed packet `buf` (a whole MAVLink 2 frame, signature block last) is validly
        signed and fresh, else why not ("bad signature", "replay"). With `commit` False nothing is
        recorded (a look at a packet that will be verified again later)."""
        buf = bytes(buf)
        reject = self._reject if commit else str
        if len(buf) <= SIGNATURE_LEN:
            return reject("unsigned")
        digest = hashlib.sha256(self.key + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, buf[-6:]):
            return reject("bad signature")
        link_id = buf[-13]
        tlow, thigh = struct.unpack("<IH", buf[-12:-6])
        ts = tlow | (thigh << 32)
        stream = (link_id, sysid, compid)
        last = self._streams.get(stream)
        now = max(self.timestamp, self._clock())
        if last is not None:
            if ts <= last:
                return reject("replay")
        elif ts + NEW_STREAM_MAX_BEHIND < now:
            return reject("replay")
        if not commit:
            return None
        self.timestamp = now
        if last is None and len(self._streams) >= self.max_streams:
            self._streams.pop(next(iter(self._streams)))  # the oldest stream
        self._streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None

    def _reject(self, why: str) -> str:
        self.rejects[why] = self.rejects.get(why, 0) + 1
        return why

    def check(self, msg) -> str | None:
        """`verify` for a received pymavlink message: "unsigned" when it carries no signature."""
        if not is_signed(msg):
            return self._reject("unsigned")
        return self.verify(msg._msgbuf, msg.get_srcSystem(), msg.get_srcComponent())


def install_verifier(mav, verifier: SignatureVerifier) -> None:
    """Make the pymavlink parser `mav` check signatures with `verifier` instead of its own
    `check_signature` (which records a stream's timestamp before verifying it). Its outgoing signing
    clock follows the verifier's, as MAVLink requires (the next timestamp we send is the max of ours
    and every verified one)."""
    mav.signing.secret_key = verifier.key

    def check_signature(msgbuf, src_system: int, src_component: int) -> bool:
        ok = verifier.verify(msgbuf, src_system, src_component) is None
        if ok:
            mav.signing.timestamp = max(mav.signing.timestamp, verifier.timestamp)
        return ok

    mav.check_signature = check_signature


def sign_outgoing(mav, key: bytes, link_id: int) -> None:
    """Make a pymavlink encoder sign everything it sends with `key` on link `link_id`."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id & 0xFF
    mav.signing.timestamp = timestamp_now()
