"""Checked command-line values: every numeric option of every command is parsed by a :class:`Number`
(or another type with a ``range_text``), which refuses what the command cannot honour (NaN,
infinity, a negative budget, a size that would not fit in memory) while the arguments are parsed.

argparse turns the refusal into ``error: voxfuse CMD: argument --x: expected ..., got '...'`` (one
line, exit status 2, through :class:`Parser`), and :func:`show_ranges` adds each option's range to
its ``--help`` text, so the message, the help and the check cannot disagree.

Example: ``count(1, 4096)("0")`` raises ``ArgumentTypeError("expected an integer from 1 to 4096,
got '0'")``; ``positive()("nan")`` raises ``... expected a number > 0, got 'nan'``.
"""

from __future__ import annotations

import argparse
import math

from ..errors import VoxfuseError

#: Seeds go to numpy and torch generators, whose common range this is.
MAX_SEED = 2**32 - 1
MAX_PORT = 65535
#: Rays per iteration: 16 x the default batch; more outgrows the memory of the batch's samples.
MAX_BATCH_RAYS = 65536
#: Marching-cubes and occupancy grids of R^3 samples (1024^3 float32: 4 GiB).
MAX_GRID_RESOLUTION = 1024
MAX_THREADS = 256
#: Camera frame rates and IMU rates (Hz).
MAX_FPS, MAX_IMU_RATE = 1000.0, 10_000.0


class Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are user errors like the others: a :class:`VoxfuseError`
    that the CLI prints as one ``error:`` line and exit status 2 (argparse's own would print the
    usage too)."""

    def error(self, message: str):
        raise VoxfuseError(f"{self.prog}: {message} (see {self.prog} --help)")


class Number:
    """An argparse ``type=``: an ``int`` or finite ``float`` within ``[lo, hi]`` (either end may be
    open or absent); ``word`` (e.g. ``"max"``) is also accepted and parsed as None."""

    def __init__(self, kind: type, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
                 hi_open: bool = False, word: str | None = None):
        self.kind, self.lo, self.hi, self.lo_open, self.hi_open, self.word = kind, lo, hi, lo_open, hi_open, word
        self.__name__ = "integer" if kind is int else "number"  # argparse names the type by this

    def __call__(self, text: str):
        if self.word is not None and text.strip().lower() == self.word:
            return None
        try:
            value = self.kind(text)
        except ValueError:
            value = None
        if value is None or not math.isfinite(value) or not self.within(value):
            what = "an integer" if self.kind is int else "a number"
            rule = f"{what} {self.range_text}" if self.lo is not None or self.hi is not None else f"a finite {what[2:]}"
            raise argparse.ArgumentTypeError(f"expected {rule}, got {text!r}")
        return value

    def within(self, value) -> bool:
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            return False
        return self.hi is None or (value < self.hi or (not self.hi_open and value == self.hi))

    @property
    def range_text(self) -> str:
        """The allowed values in words: ``>= 1``, ``> 0``, ``from 0 to 1``, ``0 <= x < 1``, ``finite``."""
        lo, hi = _fmt(self.lo), _fmt(self.hi)
        if self.lo is None and self.hi is None:
            text = "finite"
        elif self.hi is None:
            text = f"{'>' if self.lo_open else '>='} {lo}"
        elif self.lo is None:
            text = f"{'<' if self.hi_open else '<='} {hi}"
        elif not (self.lo_open or self.hi_open):
            text = f"from {lo} to {hi}"
        else:
            text = f"{lo} {'<' if self.lo_open else '<='} x {'<' if self.hi_open else '<='} {hi}"
        return text if self.word is None else f"{text} or {self.word}"


def _fmt(value: float | None) -> str:
    return "" if value is None else f"{value:g}" if isinstance(value, float) else str(value)


def count(lo: int = 1, hi: int | None = None) -> Number:
    """A whole number from ``lo`` (default 1) to ``hi`` (unbounded when None)."""
    return Number(int, lo, hi)


def seed() -> Number:
    return count(0, MAX_SEED)


def port() -> Number:
    """A TCP port; 0 = any free port."""
    return count(0, MAX_PORT)


def threads() -> Number:
    return count(1, MAX_THREADS)


def batch_rays() -> Number:
    return count(1, MAX_BATCH_RAYS)


def grid_resolution() -> Number:
    return count(8, MAX_GRID_RESOLUTION)


def positive(hi: float | None = None) -> Number:
    """A finite number > 0 (budgets, sizes, rates), at most ``hi``."""
    return Number(float, 0.0, hi, lo_open=True)


def nonnegative(hi: float | None = None) -> Number:
    """A finite number >= 0 (weights; 0 = off), at most ``hi``."""
    return Number(float, 0.0, hi)


def fraction(below_one: bool = False) -> Number:
    """A number from 0 to 1 (or below 1)."""
    return Number(float, 0.0, 1.0, hi_open=below_one)


def smoothing_rate() -> Number:
    """A diffusion rate per iteration for the grids' smoothness step: from 0 (off) to below 1/6, where
    the explicit step stops being stable (training/smoothness.py)."""
    return Number(float, 0.0, 1.0 / 6.0, hi_open=True)


def opacity() -> Number:
    """A surface level as a voxel's opacity, strictly between 0 and 1."""
    return Number(float, 0.0, 1.0, lo_open=True, hi_open=True)


def finite() -> Number:
    """Any finite number (coordinates)."""
    return Number(float)


class Box(argparse.Action):
    """``--bbox XMIN YMIN ZMIN XMAX YMAX ZMAX`` (with ``type=finite()``): each minimum below its maximum."""

    def __call__(self, parser, namespace, values, option_string=None):
        for axis, lo, hi in zip("xyz", values[:3], values[3:]):
            if not lo < hi:
                raise argparse.ArgumentError(self, f"{axis.upper()}MIN {lo:g} must be below {axis.upper()}MAX {hi:g}")
        setattr(namespace, self.dest, values)


def walk(parser: argparse.ArgumentParser, prog: tuple[str, ...] = ()):
    """``(command words, action)`` for every argument of ``parser`` and its subcommands."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, prog + (name,))
        else:
            yield prog, action


def show_ranges(parser: argparse.ArgumentParser) -> None:
    """Append each checked option's range to its help text, e.g. ``stop after S seconds (> 0)``."""
    for _, action in walk(parser):
        text = getattr(action.type, "range_text", None)
        if text is not None and action.help != argparse.SUPPRESS:
            action.help = f"{action.help} ({text})" if action.help else f"({text})"
