"""MAVLink 2 message signing for the vehicle: the shared key, and checks of received signatures.

The key format is the agent's (`hett_uav.wire.parse_signing_key`) so one key file serves
both sides: 64 hex digits are the 32-byte key itself; any other text is a passphrase whose SHA-256 is
the key, which is what MAVProxy's `signing key <passphrase>` does. The key comes from a file
(`--signing-key-file`) or the `HETT_UAV_SIGNING_KEY` environment variable, never from the command line.

Received signatures are checked here rather than by pymavlink's parser: the replay table must be
shared by every peer and link of the vehicle (pymavlink keeps one per parser, so a message replayed
from another UDP port would pass as a "new stream"). The checks themselves are the agent's too:
`hett_uav.wire_signing.SignatureVerifier`, one implementation of the MAVLink 2 rules for both ends.
"""

from __future__ import annotations

from hett_uav.wire import (  # noqa: F401
    SIGNING_ENV,
    SigningKeyError,
    load_signing_key,
    parse_signing_key,
)
from hett_uav.wire_signing import (  # noqa: F401 (re-exported for the vehicle)
    EPOCH_2015_S,
    IFLAG_SIGNED,
    MAX_STREAMS,
    NEW_STREAM_MAX_BEHIND,
    SIGNATURE_LEN,
    SignatureVerifier,
    is_signed,
    sign_outgoing,
    timestamp_now,
)


class SignatureChecker(SignatureVerifier):
    """The vehicle's verifier: one key, one replay table shared by all of its links."""
