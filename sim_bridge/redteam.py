"""Hostile MAVLink traffic for tests and benches: forged, corrupt and out-of-range frames, and floods.

Every builder returns the bytes an attacker (or a broken radio) would put on the wire, so tests feed
them through the vehicle's real parser and benches send them over loopback. `python -m
sim_bridge.redteam flood --port P --seconds S [--tcp] [--kinds ...]` floods a port from its own
process (so the flood does not share the vehicle's interpreter lock) and prints how many frames it
sent.
"""

from __future__ import annotations

import argparse
import ipaddress
import math
import os
import random
import socket
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from sim_bridge import signing  # noqa: E402

ATTACKER_SYSID = 66
NASTY_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 1e-45, -0.0, 1e9, -1e9)


def encoder(sysid: int = ATTACKER_SYSID, compid: int = 190, key: bytes | None = None, link_id: int = 7):
    """A pymavlink encoder (signing with `key` when given) whose `pack(msg)` gives wire bytes."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        signing.sign_outgoing(mav, key, link_id)
    return mav


def pack(mav, msg) -> bytes:
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, signing.timestamp_now())
    buf = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return bytes(buf)


def arm_command(mav, target_system: int = 1) -> bytes:
    return pack(mav, mav.command_long_encode(target_system, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0))


def takeoff_command(mav, target_system: int = 1) -> bytes:
    n = math.nan
    return pack(mav, mav.command_long_encode(target_system, 1, 22, 0, n, n, n, n, n, n, n))


def setpoint_local(mav, north_m: float, east_m: float, down_m: float, target_system: int = 1) -> bytes:
    return pack(mav, mav.set_position_target_local_ned_encode(0, target_system, 1, 1, 0b100111111000, north_m,
                                                              east_m, down_m, 0, 0, 0, 0, 0, 0, 0, 0))


def heartbeat(mav) -> bytes:
    return pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 0))


def bad_crc(frame: bytes) -> bytes:
    """The frame with its checksum broken (the signature block, if any, kept)."""
    b = bytearray(frame)
    signed = b[0] == 0xFD and b[2] & 1
    i = len(b) - (13 if signed else 0) - 1
    b[i] ^= 0x5A
    return bytes(b)


def tampered_signed(frame: bytes) -> bytes:
    """A signed frame with one payload byte changed and the CRC fixed: only the signature catches it."""
    b = bytearray(frame)
    b[10] ^= 0x01
    msgid = b[7] | (b[8] << 8) | (b[9] << 16)
    crc_extra = mavlink.mavlink_map[msgid].crc_extra
    end = len(b) - 13 - 2
    crc = mavlink.x25crc(bytes(b[1:end]) + bytes([crc_extra])).crc
    b[end:end + 2] = struct.pack("<H", crc)
    return bytes(b)


def unknown_id(rng: random.Random) -> bytes:
    """A MAVLink 2 frame with a message id no dialect defines, random payload and CRC."""
    n = rng.randrange(0, 40)
    msgid = rng.randrange(60000, 1 << 24)
    head = struct.pack("<BBBBBBBHB", 0xFD, n, 0, 0, rng.randrange(256), ATTACKER_SYSID, 190, msgid & 0xFFFF,
                       msgid >> 16)
    return head + bytes(rng.randrange(256) for _ in range(n + 2))


def truncated(frame: bytes, rng: random.Random) -> bytes:
    return frame[: rng.randrange(1, len(frame))]


def random_bytes(rng: random.Random, n: int | None = None) -> bytes:
    n = rng.randrange(1, 300) if n is None else n
    out = bytearray(rng.randrange(256) for _ in range(n))
    if out and rng.random() < 0.5:
        out[0] = 0xFD if rng.random() < 0.7 else 0xFE  # look like a frame start
    return bytes(out)


def nasty_float(rng: random.Random) -> float:
    return rng.choice(NASTY_FLOATS) if rng.random() < 0.7 else rng.uniform(-1e6, 1e6)


def out_of_range(mav, rng: random.Random, target_system: int = 1) -> bytes:
    """A well-formed, CRC-correct message whose numbers are NaN/Inf/huge (commands, setpoints, params, items)."""
    f = lambda: nasty_float(rng)  # noqa: E731
    kind = rng.randrange(7)
    ts = target_system
    if kind == 0:
        frame = rng.choice((1, 7, 8, 9, 3, 0))
        type_mask = rng.choice((0, 0b110111111000, 0b110111000111, 0xFFFF))
        return pack(mav, mav.set_position_target_local_ned_encode(0, ts, 1, frame, type_mask, f(), f(), f(), f(), f(),
                                                                  f(), f(), f(), f(), f(), f()))
    if kind == 1:
        return pack(mav, mav.set_position_target_global_int_encode(0, ts, 1, rng.choice((0, 3, 5, 6, 1)),
                                                                   rng.choice((0, 0b110111111000)),
                                                                   rng.randrange(-(1 << 31), 1 << 31),
                                                                   rng.randrange(-(1 << 31), 1 << 31),
                                                                   f(), f(), f(), f(), f(), f(), f(), f(), f()))
    if kind == 2:
        cmd = rng.choice((400, 176, 22, 21, 20, 192, 178, 511, 512, 300, 224, 31000))
        return pack(mav, mav.command_long_encode(ts, 1, cmd, 0, f(), f(), f(), f(), f(), f(), f()))
    if kind == 3:
        cmd = rng.choice((192, 22, 176))
        return pack(mav, mav.command_int_encode(ts, 1, rng.choice((0, 3, 5, 6, 11)), cmd, 0, 0, f(), f(), f(), f(),
                                                rng.randrange(-(1 << 31), 1 << 31), rng.randrange(-(1 << 31), 1 << 31),
                                                f()))
    if kind == 4:
        name = rng.choice((b"MPC_XY_CRUISE", b"COM_OBL_RC_ACT", b"GF_ACTION", b"NOPE", b"\xff\xfe", b"MAV_SYS_ID"))
        return pack(mav, mav.param_set_encode(ts, 1, name, f(), rng.choice((6, 9, 0, 255))))
    if kind == 5:
        return pack(mav, mav.manual_control_encode(ts, rng.randrange(-32768, 32768), rng.randrange(-32768, 32768),
                                                   rng.randrange(-32768, 32768), rng.randrange(-32768, 32768), 0))
    frame, command = rng.choice((0, 3, 5, 6, 2)), rng.choice((16, 22, 21, 17, 19))
    return pack(mav, mav.mission_item_int_encode(ts, 1, 0, frame, command,
                                                 0, 1, f(), f(), f(), f(), rng.randrange(-(1 << 31), 1 << 31),
                                                 rng.randrange(-(1 << 31), 1 << 31), f()))


KINDS = ("random", "truncated", "bad_crc", "unknown_id", "out_of_range", "unsigned", "wrong_key", "tampered")


def hostile_frame(kind: str, rng: random.Random, mav_plain, mav_wrong_key, target_system: int = 1) -> bytes:
    """One frame of the named kind (see KINDS)."""
    if kind == "random":
        return random_bytes(rng)
    if kind == "truncated":
        return truncated(out_of_range(mav_plain, rng, target_system), rng)
    if kind == "bad_crc":
        return bad_crc(out_of_range(mav_plain, rng, target_system))
    if kind == "unknown_id":
        return unknown_id(rng)
    if kind == "out_of_range":
        return out_of_range(mav_plain, rng, target_system)
    if kind == "unsigned":
        return arm_command(mav_plain, target_system) if rng.random() < 0.5 else setpoint_local(mav_plain, 0, 0, -50)
    if kind == "wrong_key":
        return arm_command(mav_wrong_key, target_system)
    if kind == "tampered":
        return tampered_signed(arm_command(mav_wrong_key, target_system))
    raise ValueError(f"unknown hostile kind {kind!r}; choose from {KINDS}")


def flood(host: str, port: int, seconds: float, kinds=KINDS, tcp: bool = False, seed: int = 0,
          max_frames: int | None = None) -> int:
    """Send hostile frames as fast as possible for `seconds` (or `max_frames`); returns frames sent.

    Only loopback targets are allowed: this is a test tool for a vehicle on this machine, never a network one.
    """
    addr = ipaddress.ip_address(socket.gethostbyname(host))
    if not addr.is_loopback:
        raise ValueError(f"flood target {host} ({addr}) is not a loopback address")
    rng = random.Random(seed)
    plain = encoder()
    wrong = encoder(key=b"\x13" * 32)
    pool = [hostile_frame(kinds[i % len(kinds)], rng, plain, wrong) for i in range(512)]
    if tcp:
        sock = socket.create_connection((host, port), timeout=2.0)
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    deadline = time.monotonic() + seconds
    try:
        while time.monotonic() < deadline and (max_frames is None or sent < max_frames):
            for frame in pool[sent % 512: sent % 512 + 32]:
                try:
                    if tcp:
                        sock.sendall(frame)
                    else:
                        sock.sendto(frame, (host, port))
                except (BlockingIOError, ConnectionRefusedError):
                    pass
                except OSError:
                    if tcp:
                        return sent
                sent += 1
    finally:
        sock.close()
    return sent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_bridge.redteam")
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("flood", help="flood a vehicle port with hostile frames")
    f.add_argument("--host", default="127.0.0.1")
    f.add_argument("--port", type=int, required=True)
    f.add_argument("--seconds", type=float, default=3.0)
    f.add_argument("--tcp", action="store_true")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    args = ap.parse_args(argv)
    n = flood(args.host, args.port, args.seconds, tuple(args.kinds), args.tcp, args.seed)
    print(f"sent {n}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
