"""Parameters: the tables, the derived quantities and the two values derived from published B."""

import dataclasses
import math

import pytest

from rada_model.linearize import linearize
from rada_model.names import Input, LinState
from rada_model.parameter_sets import (
    PUBLISHED_B_BOT_XDOT_UX,
    PUBLISHED_B_PEN_PHIDOT_UPHI,
    parameter_set,
)
from rada_model.parameters import Params

# computes only: may wait for the CPU for as long as it takes (the `pure` marker, pyproject.toml)
pytestmark = pytest.mark.pure


def test_every_field_has_unit_and_source():
    for f in dataclasses.fields(Params):
        assert "unit" in f.metadata and "source" in f.metadata, f.name
        if f.name not in ("name", "rod_inertia"):
            assert f.metadata["source"], f.name


def test_derived_quantities_from_the_thesis_formulas(params):
    p = params
    # eq. 3.24, typed from Table 4.1 and 4.5 values
    assert p.M_c == pytest.approx(2.761 + 4 * 4.8e-7 * 14**2 / 0.03**2 + 2 * 0.034 * 0.03**2,
                                  rel=1e-15)
    assert p.M_p == pytest.approx(0.588 + 0.548, rel=1e-15)  # eq. 4.1
    lp = 0.548 * 1.8288 / (2 * 1.136) + 0.588 * (1.8288 + 0.0508 / 2) / 1.136  # eq. 4.2
    assert p.l_p == pytest.approx(lp, rel=1e-15)
    assert p.J_zz_R == pytest.approx(0.5 * p.M_c * 0.1143**2, rel=1e-15)  # eq. 4.3
    jxx = (0.00449 + 0.588 * (1.8288 + 0.0254 - lp) ** 2 + 0.548 * 1.8288**2 / 12
           + 0.548 * (1.8288 - lp) ** 2)  # eq. 4.4 as printed
    assert p.J_xx == pytest.approx(jxx, rel=1e-14)
    assert p.J_zz == pytest.approx(0.5 * 0.548 * 0.0095**2 + 0.00878, rel=1e-15)  # eq. 4.5
    assert p.J_r == pytest.approx(0.06 / (96.3422 * 96.3422 * 0.2340), rel=1e-15)  # eq. 4.7
    assert p.J_tensor == ((p.J_xx, 0, 0), (0, p.J_yy, 0), (0, 0, p.J_zz))


def test_physical_rod_inertia_is_a_named_option():
    printed, physical = parameter_set(), parameter_set(rod_inertia="physical")
    rod = 0.548 * ((1.8288 - printed.l_p) ** 2 - (1.8288 / 2 - printed.l_p) ** 2)
    assert printed.J_xx - physical.J_xx == pytest.approx(rod, rel=1e-12)
    assert physical.rod_inertia == "physical" and printed.rod_inertia == "printed"


def test_a_h_and_u_nom_are_derived_from_the_published_B(params):
    # docs/model-notes.md 2.2-2.3: a_H slightly below the printed 0.0040, u_nom a little below
    # 50 % of u_max.
    assert 0.00395 <= params.a_H < 0.0040
    assert round(params.a_H, 4) == 0.0040
    assert 0.45 * params.u_max < params.u_nom < 0.5 * params.u_max
    lm = linearize(params)
    assert lm.B[LinState.XDOT, Input.X] == pytest.approx(PUBLISHED_B_BOT_XDOT_UX, rel=1e-9)
    assert lm.B[LinState.PHIDOT, Input.PHI] == pytest.approx(PUBLISHED_B_PEN_PHIDOT_UPHI, rel=1e-9)
    # Nudging either away from the derived value breaks the match.
    off = linearize(params.replace(a_H=0.0040))
    assert abs(off.B[LinState.XDOT, Input.X] / PUBLISHED_B_BOT_XDOT_UX - 1) > 5e-3


def test_table_4_6_is_the_reidentified_wheel_set():
    p = parameter_set("table-4.6")
    assert (p.K_Vw, p.K_Qw, p.mu_rx, p.mu_ry, p.mu_rpsi) == (124.6165, 124.6165, 0.1562, 0.1765,
                                                             0.1663)
    base = parameter_set("table-4.5")
    assert (p.a_H, p.u_nom) == (base.a_H, base.u_nom)
    assert p.name == "table-4.6"


def test_centre_of_mass_offsets_default_to_zero(params):
    assert params.x_cm == 0.0 and params.y_cm == 0.0
    assert params.C_t == 100.0 and params.u_sign_offset == 6656.0


def test_unknown_set_names_itself():
    with pytest.raises(ValueError, match="table-9"):
        parameter_set("table-9")


@pytest.mark.parametrize("field,value,word", [
    ("m_rod", -0.5, "m_rod"), ("l", 0.0, "parameter l "),
    ("M", math.nan, "parameter M must be a finite"),
    ("K_T", math.inf, "K_T"), ("eta_m", 1.5, "efficienc"), ("u_nom", 40000.0, "u_nom"),
])
def test_non_physical_parameters_are_refused_by_name(params, field, value, word):
    with pytest.raises(ValueError, match=word):
        params.replace(**{field: value})
