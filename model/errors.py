"""The project's one error hierarchy for bad input.

Everything a user can fix (a malformed file, a field out of range, an option that makes no sense, a
weights file that does not fit) raises an `InputError`: one line that names the file and the line or
field at fault. Callers (the CLIs, the add-on's operators) treat exactly these as expected and show the
line; any other exception is a bug and keeps its traceback in the log.

    InputError (ValueError)
    +-- MotionFormatError      motion files: BVH, AMASS, joint maps
    |   +-- BVHError
    |   +-- AmassFormatError
    |   +-- JointMapError
    +-- TrackingFormatError    VR tracking recordings (CSV / JSONL / BVH / scene matrices)
    +-- WeightsError           model weights files
    +-- OptionError            a setting out of range (steps, overlap, device, ...)

No imports beyond the standard library: every layer (and the add-on without torch) can use it.
"""
from __future__ import annotations

import os


class InputError(ValueError):
    """Bad input the user can fix; ``str(e)`` is one line naming the file and the line or field."""

    def __init__(self, message: str, *, path: str | os.PathLike | None = None, line: int | None = None,
                 field: str | None = None):
        where = ""
        if path is not None:
            where = f"{os.fspath(path)}: "
        if line is not None:
            where += f"line {line}: "
        if field is not None:
            where += f"{field}: "
        super().__init__(printable(where + str(message)))
        self.path = None if path is None else os.fspath(path)
        self.line, self.field = line, field


def printable(text: str, limit: int = 2000) -> str:
    """One line of readable text: whitespace runs -> one space, other control or unprintable characters
    (bytes of a binary file read as text) -> ``\\xNN`` escapes; cut to ``limit`` characters."""
    text = " ".join(str(text).split())
    if not text.isprintable():
        text = "".join(c if c.isprintable() else (f"\\x{ord(c):02x}" if ord(c) < 256 else f"\\u{ord(c):04x}")
                       for c in text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class MotionFormatError(InputError):
    """A motion file (AMASS .npz, full-body BVH) that cannot be read."""


class BVHError(MotionFormatError):
    """A BVH file that cannot be parsed."""


class AmassFormatError(MotionFormatError):
    """An AMASS file that cannot be read."""


class JointMapError(MotionFormatError):
    """A joint map that does not fit the skeleton (names the map and the joints)."""


class TrackingFormatError(InputError):
    """A VR tracking recording that cannot be read."""


class WeightsError(InputError):
    """A weights file that is not MMD weights or does not match its config."""


class OptionError(InputError):
    """A setting out of its range (sampling steps, overlap, device, units, ...)."""


_FILE_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)


def is_input_error(ex: BaseException) -> bool:
    """Expected failures: InputError, or the OS refusing a path the user named (missing, a folder, no access)."""
    return isinstance(ex, InputError) or isinstance(ex, _FILE_ERRORS)


def one_line(ex: BaseException) -> str:
    """An exception as one readable line (no traceback), for reports and summaries."""
    if isinstance(ex, _FILE_ERRORS) and ex.filename:
        for kind, what in ((FileNotFoundError, "file not found"), (IsADirectoryError, "is a folder, not a file"),
                           (NotADirectoryError, "not a folder"), (PermissionError, "permission denied")):
            if isinstance(ex, kind):
                return f"{what}: {ex.filename}"
    return printable(str(ex)) or type(ex).__name__
