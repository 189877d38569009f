"""Frames as USD time codes: exact, or an error naming the frame.

A USD time code is a float64. Every integer frame up to 2^53 is exact; past
it, neighbouring frames round to the same time code (frame 2^63 - 1 would be
read as 9223372036854775808), so they are refused rather than rounded. A
frame given as text or as an exact number (int, Decimal, Fraction) is also
refused when float64 cannot hold it within FRAME_TOLERANCE (e.g. 2^52 + 0.5).

``frame_label`` is the text frames get in file names and messages: the
integer for whole frames, else the shortest decimal that reads back as the
same float64 (so frames 1001.0625 and 1001.0626 never share a name, as
``"%g"`` would make them).
"""

from __future__ import annotations

import math
from decimal import Decimal, InvalidOperation
from fractions import Fraction
from numbers import Integral, Real
from typing import Any

from pointsss.errors import InputError

#: Largest |frame| a float64 time code holds exactly for every integer.
MAX_EXACT_FRAME = 2**53
#: How far (in frames) the float64 time code may lie from an exactly given frame.
FRAME_TOLERANCE = 1e-6


def exact_frame(value: Any, what: str = "frame") -> float:
    """``value`` as a float64 time code, or an InputError naming it when it is
    not a finite number, lies beyond ±2^53, or (given exactly) cannot be
    represented within FRAME_TOLERANCE."""
    if isinstance(value, bool):
        raise InputError(f"{what} must be a number, not {value!r}")
    exact: Fraction | None = None
    if isinstance(value, Integral):
        exact = Fraction(int(value))
    elif isinstance(value, (Decimal, Fraction)):
        exact = _fraction(value, what)
    elif isinstance(value, str):
        try:
            exact = _fraction(Decimal(value.strip()), what)
        except InvalidOperation:
            raise InputError(f"{what} must be a number, not {value!r}") from None
    elif not isinstance(value, Real):
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise InputError(f"{what} must be a number, not {value!r}") from None
    if exact is not None:
        if abs(exact) > MAX_EXACT_FRAME:
            raise InputError(_beyond(what, str(value).strip()))
        f = float(exact)
        if abs(Fraction(f) - exact) > Fraction(FRAME_TOLERANCE):
            raise InputError(f"{what} {str(value).strip()} cannot be held by a USD time code (float64): the nearest "
                             f"is {frame_label(f)}")
        return f
    f = float(value)
    if not math.isfinite(f):
        raise InputError(f"{what} must be finite, not {f}")
    if abs(f) > MAX_EXACT_FRAME:
        raise InputError(_beyond(what, frame_label(f)))
    return f


def _fraction(value: Decimal | Fraction, what: str) -> Fraction:
    if isinstance(value, Decimal) and not value.is_finite():
        raise InputError(f"{what} must be finite, not {value}")
    return Fraction(value)


def _beyond(what: str, text: str) -> str:
    return (f"{what} {text} lies beyond ±2^53 ({MAX_EXACT_FRAME}): a USD time code (float64) cannot tell it from "
            "its neighbours")


def frame_label(frame: float) -> str:
    """``"1001"`` for a whole frame, else the shortest round-trip decimal (``"1001.0625"``)."""
    f = float(frame)
    if f.is_integer() and abs(f) <= MAX_EXACT_FRAME:
        return str(int(f))
    return repr(f)
