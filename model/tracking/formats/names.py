"""Which device and quantity a CSV column, JSON key or BVH joint names (``HeadPosX``, ``left_controller_rot_w``,
``RightController``), and which column holds time in what unit."""
from __future__ import annotations

import re
from typing import Iterable


_HEAD_TOKENS = {"head", "hmd", "headset", "centereye", "camera", "maincamera", "eye", "eyes"}
_LEFT_TOKENS = {"left", "l", "lefthand", "leftcontroller", "lhand", "lcontroller", "ltouch", "lh",
                "lefthandcontroller", "leftwrist", "lwrist"}
_RIGHT_TOKENS = {"right", "r", "righthand", "rightcontroller", "rhand", "rcontroller", "rtouch", "rh",
                 "righthandcontroller", "rightwrist", "rwrist"}
_POS_TOKENS = {"pos", "position", "p", "loc", "location", "translation", "trans", "positions"}
_ROT_TOKENS = {"rot", "rotation", "quat", "quaternion", "q", "orientation", "ori", "orient", "rotations"}
_COMPS = ("x", "y", "z", "w")
_TIME_TOKENS = {"time", "timestamp", "t", "ts", "seconds", "sec", "secs", "elapsed", "stamp"}
_FRAME_TOKENS = {"frame", "frames", "frameindex", "framecount", "framenumber", "index", "idx", "sample"}
_DEVICE_COL_TOKENS = {"device", "name", "tracker", "role", "node", "id", "joint", "object", "source",
                      "target", "part", "bodypart", "label", "type", "controller", "hand", "devicename"}
_UNIT_TOKENS = {"s": "s", "sec": "s", "secs": "s", "seconds": "s", "ms": "ms", "msec": "ms", "millis": "ms",
                "milliseconds": "ms", "us": "us", "usec": "us", "micros": "us", "microseconds": "us",
                "ns": "ns", "nsec": "ns", "nanos": "ns", "nanoseconds": "ns"}


def name_tokens(name: str) -> list[str]:
    """Split a column/key name into lowercase tokens: ``HMDPosX`` -> [hmd, pos, x]."""
    s = re.sub(r"([a-z0-9])([A-Z])", r"\1 \2", str(name))
    s = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1 \2", s)
    return [t for t in re.split(r"[^A-Za-z0-9]+", s.lower()) if t]


def device_of(tokens: Iterable[str]) -> str | None:
    """Which tracked device a set of name tokens refers to (None if none or ambiguous)."""
    toks = set(tokens)
    found = set()
    if toks & _HEAD_TOKENS:
        found.add("head")
    if toks & _LEFT_TOKENS:
        found.add("left")
    if toks & _RIGHT_TOKENS:
        found.add("right")
    if len(found) == 2 and "head" in found and "camera" in toks:  # "left camera" etc. is not the HMD
        found.discard("head")
    return found.pop() if len(found) == 1 else None


def device_of_value(value: str) -> str | None:
    """Device from a long-layout value: head/hmd, left/left_controller/LeftHand/l, ``/user/hand/left``."""
    return device_of(name_tokens(value))


def _classify_column(name: str) -> tuple[str | None, str | None, str | None]:
    """(device, quantity 'pos'/'rot', component x/y/z/w) of a wide-layout column, None where unknown."""
    toks = name_tokens(name)
    if not toks:
        return None, None, None
    dev = device_of(toks[:-1]) if len(toks) > 1 else None
    last = toks[-1]
    qty = None
    comp = None
    if last in _COMPS:
        comp = last
        rest = toks[:-1]
    elif len(last) >= 2 and last[-1] in _COMPS and last[:-1] in (_POS_TOKENS | _ROT_TOKENS):
        comp = last[-1]
        rest = toks[:-1] + [last[:-1]]
    else:
        return dev, None, None
    rs = set(rest)
    if rs & _ROT_TOKENS:
        qty = "rot"
    elif rs & _POS_TOKENS:
        qty = "pos"
    elif comp == "w":
        qty = "rot"
    else:
        qty = "pos?"  # bare x/y/z: a position unless the device also has rotation x/y/z without a name
    if dev is None:
        dev = device_of(rest)
    return dev, qty, comp


def _is_time_name(name: str) -> int:
    """2 for a time column, 1 for a frame-number column, 0 otherwise."""
    toks = name_tokens(name)
    if not toks or device_of(toks) is not None:
        return 0
    ts = set(toks)
    if ts & _TIME_TOKENS or (len(toks) == 1 and toks[0] in _UNIT_TOKENS and toks[0] != "s"):
        return 2
    if ts & _FRAME_TOKENS:
        return 1
    return 0


def _time_units_from_name(name: str) -> str | None:
    toks = name_tokens(name)
    for t in reversed(toks):
        if t in _UNIT_TOKENS and not (t == "s" and len(toks) == 1):
            return _UNIT_TOKENS[t]
    if set(toks) & _FRAME_TOKENS and not set(toks) & _TIME_TOKENS:
        return "frames"
    return None
