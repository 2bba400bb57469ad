"""The argument types and the parser class the commands share."""

from __future__ import annotations

import argparse
import math


class Parser(argparse.ArgumentParser):
    """argparse with usage errors in one line (the error, then the command's usage)."""

    def error(self, message: str):
        usage = " ".join(self.format_usage().split())  # names the subcommand: "usage: facemorph synthetic ..."
        self.exit(2, f"facemorph: error: {message} ({usage})\n")


def number(kind: type, low: float | None = None, strict: bool = False, high: float | None = None):
    """An argparse type: an int or a finite float, at least ``low`` (above it when ``strict``), at most ``high``."""

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, got {text!r}")
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if low is not None and (v < low or (strict and v == low)):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {low:g}, got {text}")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"must be <= {high:g}, got {text}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


#: A count (an integer >= 1) and a length in mm (a finite number > 0).
COUNT = number(int, 1)
LENGTH = number(float, 0.0, strict=True)
