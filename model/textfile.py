"""Reading a text file line by line, header first, with the checks every text reader needs.

Standard library only (the tracking readers run inside Blender without torch). ``open_text(path,
error)`` looks at the first few KB before anything else is read: a UTF-8 or UTF-16 byte-order mark is
honoured (and dropped), binary data (NUL bytes, many control bytes) is refused at once with one line,
so 200 MB of junk costs a few KB of reading. ``lines()`` then yields ``(line number, text)`` one at a
time (``\\n``, ``\\r\\n`` and ``\\r`` endings), decoding each line as UTF-8 and falling back to Latin-1
for that line; a line longer than ``MAX_LINE_BYTES`` is refused (a text recording has short lines).
"""
from __future__ import annotations

import codecs
import io
import os
from typing import IO, Iterator

from .errors import InputError

MAX_LINE_BYTES = 1 << 20  # 1 MiB: no line of a tracking or motion text file comes near it
SNIFF_BYTES = 8192
_CONTROL = bytes(b for b in range(32) if b not in b"\t\n\r\x0b\x0c") + b"\x7f"


class TextFile:
    """A text file opened for line-by-line reading (see the module docstring); a context manager."""

    def __init__(self, path: str | os.PathLike, error: type[InputError] = InputError,
                 what: str = "a text file") -> None:
        self.path = os.fspath(path)
        self.error = error
        self.kind = what
        self.size = os.path.getsize(self.path)
        self._raw: IO[bytes] = open(self.path, "rb")
        try:
            head = self._raw.read(SNIFF_BYTES)
            self._text: IO[str] | None = None
            self._start = 0
            if head.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
                self._raw.seek(0)
                self._text = io.TextIOWrapper(self._raw, encoding="utf-16", errors="replace", newline="")
            else:
                skip = len(codecs.BOM_UTF8) if head.startswith(codecs.BOM_UTF8) else 0
                body = head[skip:]
                bad = sum(body.count(bytes([c])) for c in _CONTROL)
                if b"\x00" in body or bad > max(4, len(body) // 50):
                    raise error(f"not {what}: binary data ({bad} control bytes in the first {len(head)} bytes)",
                                path=self.path)
                self._raw.seek(skip)
                self._start = skip
        except BaseException:
            self._raw.close()
            raise

    def __enter__(self) -> "TextFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._text is not None:
            self._text.close()
        self._raw.close()

    def _read_line(self) -> str | None:
        if self._text is not None:
            s = self._text.readline(MAX_LINE_BYTES + 1)
            raw_len = len(s)
        else:
            b = self._raw.readline(MAX_LINE_BYTES + 1)
            raw_len = len(b)
            try:
                s = b.decode("utf-8")
            except UnicodeDecodeError:
                s = b.decode("latin-1")
        if not s:
            return None
        if raw_len > MAX_LINE_BYTES and not s.endswith(("\n", "\r")):
            raise LineTooLong()
        return s

    def chunks(self, size: int = 1 << 16) -> Iterator[str]:
        """The whole text from its start (after any BOM), in pieces of about ``size`` characters, for formats
        whose values may span or exceed lines (a JSON document); undecodable bytes become U+FFFD."""
        if self._text is not None:
            self._text.seek(0)
            while True:
                piece = self._text.read(size)
                if not piece:
                    return
                yield piece
        self._raw.seek(self._start)
        dec = codecs.getincrementaldecoder("utf-8")(errors="replace")
        while True:
            b = self._raw.read(size)
            piece = dec.decode(b, final=not b)
            if piece:
                yield piece
            if not b:
                return

    def lines(self) -> Iterator[tuple[int, str]]:
        """(1-based line number, line without its ending), one at a time, from the start of the text."""
        if self._text is not None:
            self._text.seek(0)
        else:
            self._raw.seek(self._start)
        n = 0
        while True:
            try:
                s = self._read_line()
            except LineTooLong:
                raise self.error(f"line longer than {MAX_LINE_BYTES // 1024} KB: not {self.kind}",
                                 path=self.path, line=n + 1) from None
            if s is None:
                return
            if "\r" in s.rstrip("\r\n"):
                parts = s.replace("\r\n", "\n").replace("\r", "\n").split("\n")
                if parts and parts[-1] == "":
                    parts.pop()
                for part in parts:
                    n += 1
                    yield n, part
                continue
            n += 1
            yield n, s.rstrip("\r\n")


class LineTooLong(Exception):
    """Internal: a line over MAX_LINE_BYTES."""


def open_text(path: str | os.PathLike, error: type[InputError] = InputError, what: str = "a text file") -> TextFile:
    """Open ``path`` for ``TextFile.lines()``; ``error`` (an InputError class) names what is refused."""
    return TextFile(path, error, what)


def text_lines(text: str) -> Iterator[tuple[int, str]]:
    """The same (line number, line) pairs for text already in memory (a leading BOM dropped)."""
    if text.startswith("\ufeff"):
        text = text[1:]
    return enumerate(text.splitlines(), start=1)
