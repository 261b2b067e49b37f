"""Numbers as a person reads them: ``60 000``, ``182.4``, ``0.0123``, ``3.2·10⁻⁵``.

Python's ``g`` formats write ``6e+04`` and ``-0.0``, which a reader of the console or of
``rada compare`` has to decode. :func:`readable` writes a number with a fixed count of
significant digits: in plain decimals between 10⁻³ and 10⁶, its thousands grouped by a
narrow space (``25 470``); outside that range as a mantissa times a power of ten with a
superscript exponent (``1.2·10⁶``); never a negative zero; ``inf`` as ``∞``. :func:`fixed`
is the same without the exponent form, for a column of a table with its decimals given (a
percentage: ``-0.0`` becomes ``0.0``). The console's texts and ``rada compare``'s report use
these two; JSON output keeps the plain numbers.
"""

from __future__ import annotations

import math

THIN = "\u202f"
"""The narrow no-break space between groups of three digits."""
SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")
PLAIN_MIN = 1e-3
PLAIN_MAX = 1e6


def _group(digits: str, sep: str) -> str:
    """``12345.6`` as ``12 345.6`` (the integer part grouped by three)."""
    head, dot, tail = digits.partition(".")
    sign = "-" if head.startswith("-") else ""
    head = head.lstrip("-")
    if len(head) > 4:  # 1000-9999 stay whole, as a reader expects
        groups = []
        while head:
            groups.append(head[-3:])
            head = head[:-3]
        head = sep.join(reversed(groups))
    return sign + head + dot + tail


def readable(value: float | None, digits: int = 4, sep: str = THIN, none: str = "-") -> str:
    """``value`` with ``digits`` significant digits, as a person reads it (module docstring).

    Parameters
    ----------
    value : float or None
    digits : int
        Significant digits (trailing zeros after the point are dropped: ``0.5``, not
        ``0.5000``).
    sep : str
        Between groups of three digits (a plain space for a terminal's aligned columns).
    none : str
        What ``None`` (and NaN) read as.
    """
    if value is None:
        return none
    v = float(value)
    if math.isnan(v):
        return none
    if math.isinf(v):
        return "∞" if v > 0 else "-∞"
    if v == 0.0:
        return "0"
    mag = math.floor(math.log10(abs(v)))
    rounded = float(f"{v:.{digits - 1}e}")  # to the significant digits first
    if rounded != 0.0:
        mag = math.floor(math.log10(abs(rounded)))
    if PLAIN_MIN <= abs(rounded) < PLAIN_MAX:
        decimals = max(0, digits - 1 - mag)
        text = f"{rounded:.{decimals}f}"
        if "." in text:
            text = text.rstrip("0").rstrip(".")
        if text in ("-0", ""):
            text = "0"
        return _group(text, sep)
    mantissa = rounded / 10.0 ** mag
    m = f"{mantissa:.{digits - 1}f}".rstrip("0").rstrip(".")
    return f"{m}·10{str(mag).translate(SUPERSCRIPT)}"


def fixed(value: float | None, decimals: int, sep: str = THIN, none: str = "-") -> str:
    """``value`` with ``decimals`` decimals, its thousands grouped, never ``-0.0``."""
    if value is None:
        return none
    v = float(value)
    if math.isnan(v):
        return none
    if math.isinf(v):
        return "∞" if v > 0 else "-∞"
    text = f"{v:.{decimals}f}"
    if float(text) == 0.0:
        text = text.lstrip("-")
    return _group(text, sep)


def signed(value: float | None, digits: int = 4, sep: str = THIN, none: str = "-") -> str:
    """As :func:`readable` with a ``+`` on positive values (a difference)."""
    text = readable(value, digits, sep, none)
    if value is not None and not math.isnan(float(value)) and float(value) > 0 \
            and text not in ("0", none):
        return "+" + text
    return text
