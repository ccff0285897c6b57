"""Argument types of the ``lgi`` commands: numbers that must be whole, positive or finite.

Each is an ``argparse`` ``type=``: a bad value is refused while the command line is parsed, before any
work, as one line naming the option (``lgi verify: error: argument --threshold-mm: ...``), exit 2.
"""

from __future__ import annotations

import argparse
import math

__all__ = ["whole", "number", "LgiArgumentParser"]


class LgiArgumentParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line (no usage block), exit status 2."""

    def error(self, message):  # noqa: D401 - argparse's hook
        if message.endswith("expected one argument"):
            # argparse takes a value such as "-1,2" for an option, and says only that the value is missing.
            message += "; a value that starts with '-' is written --option=VALUE"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def whole(minimum: int = 0):
    """A whole number >= ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {value}")
        return value

    parse.__name__ = f"whole number >= {minimum}"
    return parse


def number(minimum: float | None = None, *, strict: bool = False, below: float | None = None,
           maximum: float | None = None):
    """A finite number (never NaN or infinity), >= ``minimum`` (> with ``strict``), < ``below`` and
    <= ``maximum``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        if minimum is not None and (value <= minimum if strict else value < minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g}, got {value:g}")
        if below is not None and value >= below:
            raise argparse.ArgumentTypeError(f"must be < {below:g}, got {value:g}")
        if maximum is not None and value > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum:g}, got {value:g}")
        return value

    parse.__name__ = "number"
    return parse
