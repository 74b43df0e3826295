"""Wire definitions shared by the agent and any vehicle it talks to: the camera protocol and signing keys.

Both ends import these (the agent's camera client and link, sim_bridge's camera server and signing), so
one definition fixes the format; `docs/camera-protocol.md` documents it.
"""

from __future__ import annotations

import hashlib
import os
import struct
from pathlib import Path

from hett_uav.errors import HettError

# -- camera protocol (docs/camera-protocol.md) --------------------------------------------------------------
CAMERA_REQUEST_FMT = "<4sHH"  # magic, version, op
CAMERA_REQUEST_MAGIC = b"HCRQ"
CAMERA_RESPONSE_FMT = "<4sHHIdddddddd6HI"  # magic, version, status, seq, 8 doubles, 6 sizes, payload bytes
CAMERA_RESPONSE_MAGIC = b"HCFR"
CAMERA_VERSION = 1
CAMERA_OP_CAPTURE = 1
#: lockstep: run the vehicle's clock up to the f64 sim time that follows the request, then hold it there
CAMERA_OP_RUN_UNTIL = 2
CAMERA_RUN_UNTIL_ARG_FMT = "<d"
CAMERA_STATUS_OK, CAMERA_STATUS_BAD_REQUEST, CAMERA_STATUS_RENDER_FAILED = 0, 1, 2
CAMERA_STATUS_LOCKSTEP_REFUSED = 3
CAMERA_STATUS_TEXT = {CAMERA_STATUS_BAD_REQUEST: "bad request", CAMERA_STATUS_RENDER_FAILED: "render failed",
                      CAMERA_STATUS_LOCKSTEP_REFUSED: "lockstep refused"}
CAMERA_REQUEST_SIZE = struct.calcsize(CAMERA_REQUEST_FMT)
CAMERA_RESPONSE_SIZE = struct.calcsize(CAMERA_RESPONSE_FMT)
CAMERA_MAX_PAYLOAD_BYTES = 64 * 1024 * 1024

# -- MAVLink 2 signing keys ---------------------------------------------------------------------------------
SIGNING_ENV = "HETT_UAV_SIGNING_KEY"


class SigningKeyError(HettError):
    """A signing key that is empty, unreadable or of the wrong size."""


def parse_signing_key(text: str) -> bytes:
    """Key text -> 32 bytes: 64 hex digits are the key itself, anything else a passphrase hashed with
    SHA-256, as MAVProxy's `signing key <passphrase>` does."""
    text = text.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    if not text:
        raise SigningKeyError("empty signing key")
    return hashlib.sha256(text.encode("utf-8")).digest()


def load_signing_key(path: str | Path | None = None, environ: dict | None = None) -> bytes | None:
    """The key from the file `path` if given, else from $HETT_UAV_SIGNING_KEY, else None (signing off).

    Keys never come from the command line in clear: a file or the environment only."""
    if path is not None:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise SigningKeyError(f"cannot read signing key file {path}: {exc}") from None
        try:
            return parse_signing_key(text)
        except SigningKeyError:
            raise SigningKeyError(f"signing key file {path}: empty signing key") from None
    env = os.environ if environ is None else environ
    if env.get(SIGNING_ENV, "").strip():
        return parse_signing_key(env[SIGNING_ENV])
    return None
