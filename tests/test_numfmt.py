"""Numbers as a person reads them (app/numfmt.py): no ``6e+04``, no ``-0.0``."""

import math

import pytest

from app.numfmt import THIN, fixed, readable, signed

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


@pytest.mark.parametrize("value, text", [
    (60000, f"60{THIN}000"), (6e4, f"60{THIN}000"), (25470.3, f"25{THIN}470"),
    (48000, f"48{THIN}000"), (1800, "1800"), (182.37758, "182.4"), (120.0, "120"),
    (0.5, "0.5"), (0.0123, "0.0123"), (0.001, "0.001"), (999999, "1·10⁶"),
    (1.2e6, "1.2·10⁶"), (3.2e-5, "3.2·10⁻⁵"), (0.000999, "9.99·10⁻⁴"), (-1e-9, "-1·10⁻⁹"),
    (0, "0"), (-0.0, "0"), (-182.4, "-182.4"), (99999.6, f"100{THIN}000"),
    (None, "-"), (math.nan, "-"), (math.inf, "∞"),
])
def test_readable_numbers(value, text):
    assert readable(value) == text


def test_no_number_is_written_in_e_notation_or_as_negative_zero():
    for e in range(-12, 13):
        for m in (1.0, 2.547, -6.0, 9.9999):
            text = readable(m * 10.0 ** e)
            assert "e" not in text and "E" not in text, text
    for v in (-0.0, -0.0004, -1e-12):
        assert fixed(v, 1) == "0.0"
    assert fixed(-12345.67, 2) == f"-12{THIN}345.67" and fixed(93.24, 1) == "93.2"


def test_separator_and_signs():
    assert readable(60000, sep=" ") == "60 000"
    assert signed(0.5) == "+0.5" and signed(-0.5) == "-0.5" and signed(0.0) == "0"
    assert readable(3.14159, digits=3) == "3.14" and readable(2.0, digits=3) == "2"
