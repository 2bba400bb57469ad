"""The tokenizer: a cursor over an EX file's lines, with token, number and rest-of-line reads that know the
line, so every error names the file and line."""

from __future__ import annotations

import math
import re

import numpy as np

from ...errors import FileFormatError

_TOKEN = re.compile(r"\s*(\S+)")
INT = re.compile(r"[+-]?\d+$")


class Cursor:
    """A position in the text (line, column) with token, number and rest-of-line reads that know the line."""

    def __init__(self, path: str, text: str) -> None:
        self.path = path
        self.text = text
        self.lines = text.splitlines()
        self.i = 0
        self.c = 0

    @property
    def lineno(self) -> int:
        return min(self.i, max(len(self.lines) - 1, 0)) + 1

    def error(self, reason: str, line: int | None = None) -> FileFormatError:
        return FileFormatError(self.path, self.lineno if line is None else line, reason)

    def skip(self) -> bool:
        """Skip white space over lines; False at the end of the file."""
        while self.i < len(self.lines):
            m = _TOKEN.match(self.lines[self.i], self.c)
            if m:
                self.c = m.start(1)
                return True
            self.i += 1
            self.c = 0
        return False

    def peek_line(self) -> str | None:
        """The rest of the current line from the next non-blank character, without consuming it."""
        return self.lines[self.i][self.c :].rstrip() if self.skip() else None

    def rest(self, what: str) -> str:
        """Consume and return the rest of the current line (stripped)."""
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        s = self.lines[self.i][self.c :].strip()
        self.i += 1
        self.c = 0
        return s

    def expect(self, pattern: str, expected: str) -> tuple[re.Match, int]:
        """Consume the next line, which must match ``pattern``: the match and the line's number."""
        self.skip()
        ln = self.lineno
        text = self.rest(expected)
        m = re.fullmatch(pattern, text)
        if not m:
            raise self.error(f"expected {expected}, got {text!r}", ln)
        return m, ln

    def token(self, what: str) -> str:
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        m = _TOKEN.match(self.lines[self.i], self.c)
        assert m is not None  # skip() stopped on a non-blank character
        self.c = m.end(1)
        return m.group(1)

    def peek_token(self) -> str | None:
        if not self.skip():
            return None
        m = _TOKEN.match(self.lines[self.i], self.c)
        assert m is not None  # skip() stopped on a non-blank character
        return m.group(1)

    def _chunks(self, n: int, what: str, noun: str) -> list[tuple[int, list[str]]]:
        """``n`` tokens as (line number, tokens) chunks, a whole line at a time where it holds no more."""
        chunks: list[tuple[int, list[str]]] = []
        got = 0
        while got < n:
            if not self.skip():
                raise self.error(f"unexpected end of file after {got} of {n} {noun} of {what} (truncated file?)")
            ln = self.lineno
            toks = self.lines[self.i][self.c :].split()
            if len(toks) <= n - got:
                self.i += 1
                self.c = 0
            else:
                toks = [self.token(what) for _ in range(n - got)]
            chunks.append((ln, toks))
            got += len(toks)
        return chunks

    def floats(self, n: int, what: str) -> np.ndarray:
        """``n`` finite real numbers over any number of lines."""
        out: list[float] = []
        for ln, toks in self._chunks(n, what, "values"):
            try:
                vals = [float(t) for t in toks]
            except ValueError:
                k = next(k for k, t in enumerate(toks) if not _is_float(t))
                raise self.error(
                    f"{what}: expected {n} values, found {len(out) + k} before {toks[k]!r} (wrong value count)", ln
                )
            bad = [t for t, v in zip(toks, vals) if not math.isfinite(v)]
            if bad:
                raise self.error(f"{what}: value {bad[0]!r} is not finite (NaN or infinity)", ln)
            out.extend(vals)
        return np.asarray(out, dtype=np.float64)

    def ints(self, n: int, what: str) -> list[int]:
        """``n`` integers over any number of lines."""
        out: list[int] = []
        for ln, toks in self._chunks(n, what, "identifiers"):
            for t in toks:
                if not INT.match(t):
                    raise self.error(f"{what}: expected {n} integers, found {len(out)} before {t!r} (wrong value count)", ln)
                out.append(int(t))
        return out

    def string(self, what: str) -> str:
        """A quoted ("..." or '...', backslash escapes) or white-space delimited string."""
        if not self.skip():
            raise self.error(f"unexpected end of file while reading {what} (truncated file?)")
        line = self.lines[self.i]
        q = line[self.c]
        if q not in "\"'":
            return self.token(what)
        out, j = [], self.c + 1
        while j < len(line):
            ch = line[j]
            if ch == "\\" and j + 1 < len(line):
                nxt = line[j + 1]
                out.append({"n": "\n", "t": "\t", "r": "\r"}.get(nxt, nxt))
                j += 2
                continue
            if ch == q:
                self.c = j + 1
                return "".join(out)
            out.append(ch)
            j += 1
        raise self.error(f"unterminated quoted string in {what}")

    def expect_no_more_numbers(self, what: str) -> None:
        """Raise if the next token is a number: a block had more values than its header declares."""
        tok = self.peek_token()
        if tok is not None and _is_float(tok):
            raise self.error(f"{what}: more values than the template declares (wrong value count); next is {tok!r}")




def _is_float(tok: str) -> bool:
    try:
        float(tok)
    except ValueError:
        return False
    return True


def key_values(text: str, cur: Cursor, ln: int) -> dict[str, str]:
    """``, key=value, key=value`` (leading comma optional) → dict."""
    out = {}
    for part in [p for p in text.strip().strip(",").split(",") if p.strip()]:
        if "=" not in part:
            raise cur.error(f"expected key=value, got {part.strip()!r}", ln)
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip().strip('"')
    return out
