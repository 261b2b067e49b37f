"""The RADA parameters: thesis Tables 4.1-4.6, each field with its unit and source.

Derived quantities (M_c, M_p, l_p, the inertia tensor, J_zz_R, J_r, ...) are properties computed
from the fields, never typed in twice. Two named wheel sets exist: ``table-4.5`` (the values the
thesis's linearisation and controllers were computed with, the default) and ``table-4.6`` (a later
re-identification of the wheel motors and rolling resistance). A slider edit makes a new object with
``dataclasses.replace``; ``Params.validate`` refuses non-physical values with a ``ValueError`` that
names the field.

Two values the thesis does not print precisely (``a_H`` and ``u_nom``) are derived from the
published matrices by ``rada_model.parameter_sets``, which builds the named sets.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from typing import Literal

RodInertia = Literal["printed", "physical"]


def _p(value: float, unit: str, source: str, doc: str):
    return field(default=value, metadata={"unit": unit, "source": source, "doc": doc})


@dataclass(frozen=True)
class Params:
    """All model parameters (SI units). Field metadata holds unit, thesis source and meaning."""

    # Table 4.1, masses
    M: float = _p(2.761, "kg", "Table 4.1", "mass of the cart")
    m_w: float = _p(0.034, "kg", "Table 4.1", "mass of one wheel")
    m_quad: float = _p(0.588, "kg", "Table 4.1", "mass of the quadrotor system")
    m_rod: float = _p(0.548, "kg", "Table 4.1", "mass of the pendulum rod")
    g: float = _p(9.81, "m/s^2", "Table 4.1", "gravity")
    # Table 4.2, lengths
    l_quad: float = _p(0.0508, "m", "Table 4.2", "height of the quadrotor system")
    l: float = _p(1.8288, "m", "Table 4.2", "length of the pendulum")  # noqa: E741 - the thesis's l
    l_mot: float = _p(0.0413, "m", "Table 4.2", "top of the pendulum to the propeller centre")
    r_w: float = _p(0.03, "m", "Table 4.2", "wheel radius")
    r_rod: float = _p(0.0095, "m", "Table 4.2", "rod radius")
    R_r: float = _p(0.1143, "m", "Table 4.2", "cart radius (centre to wheel)")
    # Table 4.3, inertias
    J_mbody: float = _p(0.00449, "kg m^2", "Table 4.3", "quad system inertia about roll/pitch")
    J_quad_zz: float = _p(0.00878, "kg m^2", "Table 4.3", "quad system inertia about yaw")
    # Table 4.4, propeller motors
    tau: float = _p(0.06, "s", "Table 4.4", "time rise of motor and propeller")
    K_V: float = _p(96.3422, "rad/(V s)", "Table 4.4", "propeller motor velocity constant")
    K_Q: float = _p(96.3422, "A/(N m)", "Table 4.4",
                    "propeller motor inverse torque constant (model notes, eq. 3.28)")
    R_m: float = _p(0.2340, "ohm", "Table 4.4", "propeller motor resistance")
    i_f: float = _p(0.422, "A", "Table 4.4", "propeller motor friction current")
    V_quad: float = _p(14.8, "V", "Table 4.4", "nominal propeller battery voltage")
    u_max: float = _p(30000.0, "1", "Table 4.4", "maximum propeller command")
    K_T: float = _p(7.9e-6, "N/(rad/s)^2", "Table 4.4", "propeller thrust constant")
    K_d: float = _p(2.3765e-7, "N m/(rad/s)^2", "Table 4.4", "propeller drag constant")
    delta_T: float = _p(2.8194e-4, "N/((m/s)(rad/s))", "Table 4.4",
                        "propeller thrust velocity adjustment (eq. 3.30)")
    # Table 4.5 (default) / 4.6, wheels
    K_Vw: float = _p(127.6347, "rad/(V s)", "Table 4.5", "wheel motor velocity constant")
    K_Qw: float = _p(127.6347, "A/(N m)", "Table 4.5", "wheel motor inverse torque constant")
    R_mw: float = _p(1.4075, "ohm", "Table 4.5", "wheel motor + H-bridge resistance")
    V_bat: float = _p(7.4, "V", "Table 4.5", "nominal wheel battery voltage")
    u_w_max: float = _p(65535.0, "1", "Table 4.5", "maximum wheel command (model notes)")
    mu_rx: float = _p(0.1014, "1", "Table 4.5", "rolling resistance coefficient, x")
    mu_ry: float = _p(0.1014, "1", "Table 4.5", "rolling resistance coefficient, y")
    mu_rpsi: float = _p(0.1014, "1", "Table 4.5", "rolling resistance coefficient, yaw")
    K_g: float = _p(14.0, "1", "Table 4.5", "wheel gearbox ratio")
    eta_m: float = _p(0.87, "1", "Table 4.5", "wheel motor efficiency")
    eta_g: float = _p(0.80, "1", "Table 4.5", "wheel gearbox efficiency")
    a_H: float = _p(0.0040, "1", "Table 4.5 (printed rounded); derived from eq. 7.12",
                    "H-bridge slope")
    u_wg: float = _p(256.0, "1", "Table 4.5", "H-bridge command gain adjustment")
    u_dead: float = _p(5632.0, "1", "Table 4.5", "H-bridge dead zone (eq. 3.36)")
    J_m: float = _p(4.8e-7, "kg m^2", "Table 4.5", "wheel motor rotor inertia")
    # Not in the tables
    u_nom: float = _p(15000.0, "1", "derived from eq. 7.5 via eq. 3.29 (model notes)",
                      "nominal propeller command of eq. 3.37")
    u_sign_offset: float = _p(6656.0, "1", "eq. 3.37", "wheel command offset times sign(ref)")
    C_t: float = _p(100.0, "s/m", "eq. 3.27", "steepness of the smooth sign")
    x_cm: float = _p(0.0, "m", "eq. 3.2", "pendulum centre-of-mass offset, body x")
    y_cm: float = _p(0.0, "m", "eq. 3.2", "pendulum centre-of-mass offset, body y")
    wheel_ovality: float = _p(0.0, "N", "chapter 8",
                              "amplitude of the sinusoidal wheel force at twice the wheel speed")
    # Candidate mechanisms the thesis's model leaves out (docs/profiles.md, "Mechanisms"):
    # each 0 is off, and with all off the model is the thesis's, to the bit.
    wheel_slew: float = _p(0.0, "PWM/s", "mechanism (thesis 5.2, 6.3)",
                           "most a wheel's command changes per second on its way to the "
                           "H-bridge (0: no limit)")
    wheel_traction: float = _p(0.0, "N", "mechanism (thesis 3.5.1, 5.2)",
                               "most force a wheel passes to the floor before it slips (0: no "
                               "slip)")
    wheel_lag: float = _p(0.0, "s", "mechanism (eq. 3.25 is quasi-static)",
                          "time constant of a wheel's drive behind its command (0: none)")
    propeller_lag: float = _p(0.0, "s", "mechanism (thesis 3.6.1, 8.1)",
                              "time constant of a propeller's command behind the controller's "
                              "(ESC input filtering; 0: none)")
    mast_flex_hz: float = _p(0.0, "Hz", "mechanism (thesis 8.1)",
                             "first bending mode of the mast as the camera sees its top "
                             "(0: rigid)")
    mast_flex_damping: float = _p(0.05, "1", "mechanism (thesis 8.1)",
                                  "damping ratio of that mode")
    rod_inertia: RodInertia = field(default="printed", metadata={
        "unit": "", "source": "eq. 4.4 / model notes",
        "doc": "'printed': eq. 4.4 as printed (the thesis model); 'physical': uniform-rod "
               "parallel-axis term m_rod (l/2 - l_p)^2"})
    name: str = field(default="table-4.5", metadata={"unit": "", "source": "", "doc": "set name"})

    # ------------------------------------------------------------------ derived quantities
    @property
    def M_c(self) -> float:
        """Lumped cart mass [kg], eq. 3.24 (as printed, including its ``2 m_w r_w^2`` term)."""
        return self.M + 4.0 * self.J_m * self.K_g**2 / self.r_w**2 + 2.0 * self.m_w * self.r_w**2

    @property
    def M_p(self) -> float:
        """Pendulum mass [kg], eq. 4.1."""
        return self.m_quad + self.m_rod

    @property
    def M_tot(self) -> float:
        """Cart plus pendulum [kg]."""
        return self.M_c + self.M_p

    @property
    def l_p(self) -> float:
        """Pivot to pendulum centre of mass [m], eq. 4.2."""
        return (self.m_rod * self.l / (2.0 * self.M_p)
                + self.m_quad * (self.l + self.l_quad / 2.0) / self.M_p)

    @property
    def h_top(self) -> float:
        """Pivot to the propeller centre, where f_x and f_y act [m] (l + l_mot, eq. 3.18)."""
        return self.l + self.l_mot

    @property
    def J_zz_R(self) -> float:
        """Cart yaw inertia [kg m^2], eq. 4.3."""
        return 0.5 * self.M_c * self.R_r**2

    @property
    def J_xx(self) -> float:
        """Pendulum roll inertia about its centre of mass [kg m^2], eq. 4.4 (= J_yy).

        ``rod_inertia='printed'`` uses the rod term ``m_rod (l - l_p)^2`` as printed, which the
        published A needs (docs/model-notes.md 1.7); ``'physical'`` uses ``m_rod (l/2 - l_p)^2``.
        """
        rod_arm = self.l - self.l_p if self.rod_inertia == "printed" else self.l / 2.0 - self.l_p
        return (self.J_mbody + self.m_quad * (self.l + self.l_quad / 2.0 - self.l_p) ** 2
                + self.m_rod * self.l**2 / 12.0 + self.m_rod * rod_arm**2)

    @property
    def J_yy(self) -> float:
        """Pendulum pitch inertia [kg m^2], eq. 4.4."""
        return self.J_xx

    @property
    def J_zz(self) -> float:
        """Pendulum yaw inertia [kg m^2], eq. 4.5."""
        return 0.5 * self.m_rod * self.r_rod**2 + self.J_quad_zz

    @property
    def J_tensor(self) -> tuple[tuple[float, float, float], ...]:
        """Pendulum inertia tensor about its centre of mass, body frame, eq. 4.6."""
        return ((self.J_xx, 0.0, 0.0), (0.0, self.J_yy, 0.0), (0.0, 0.0, self.J_zz))

    @property
    def J_r(self) -> float:
        """Effective rotor + propeller inertia [kg m^2], eq. 4.7."""
        return self.tau / (self.K_V * self.K_Q * self.R_m)

    @property
    def wheel_force_gain(self) -> float:
        """Prefactor of eq. 3.25, ``eta_g K_g eta_m / (K_Qw R_mw r_w^2)`` [1/(m ohm)]
        (docs/model-notes.md 1.4)."""
        return self.eta_g * self.K_g * self.eta_m / (self.K_Qw * self.R_mw * self.r_w**2)

    # ------------------------------------------------------------------ checks
    def validate(self) -> "Params":
        """Refuse non-physical values: ``ValueError`` naming the field. Returns self.

        The instance is immutable, so a passed check is remembered (batches of thousands of
        parameter sets are validated by ``replace`` and again by the simulator)."""
        if self.__dict__.get("_valid"):
            return self
        for f in _numeric_fields():
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise ValueError(f"parameter {f.name} must be a finite number, got {v!r}")
            if f.name in _POSITIVE and not v > 0.0:
                raise ValueError(f"parameter {f.name} must be positive, got {v!r}"
                                 f" [{f.metadata['unit']}]")
            if f.name in _NONNEG and v < 0.0:
                raise ValueError(f"parameter {f.name} must not be negative, got {v!r}"
                                 f" [{f.metadata['unit']}]")
        if self.rod_inertia not in ("printed", "physical"):
            raise ValueError(f"parameter rod_inertia must be 'printed' or 'physical', got "
                             f"{self.rod_inertia!r}")
        if self.eta_m > 1.0 or self.eta_g > 1.0:
            raise ValueError("parameters eta_m and eta_g are efficiencies and must not exceed 1")
        if not 0.0 < self.u_nom < self.u_max:
            raise ValueError(f"parameter u_nom must lie in (0, u_max), got {self.u_nom!r}")
        if self.u_dead >= self.u_w_max:
            raise ValueError("parameter u_dead must be below u_w_max")
        for name, (lo, hi) in PHYSICAL_RANGES.items():
            v = getattr(self, name)
            if not lo <= v <= hi:
                raise ValueError(f"parameter {name} = {v!r} [{_UNITS[name]}] is outside "
                                 f"{lo:g}..{hi:g}, the range a RADA robot can have")
        if self.mast_flex_hz >= 25.0:
            raise ValueError("parameter mast_flex_hz must be below 25 Hz (the plant is sampled "
                             "at 100 Hz)")
        object.__setattr__(self, "_valid", True)  # not a field: no effect on ==, hash, repr
        return self

    def replace(self, **changes) -> "Params":
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes).validate()

    def table(self) -> list[tuple[str, float | str, str, str]]:
        """(name, value, unit, source) rows for every field, then the derived quantities."""
        rows = [(f.name, getattr(self, f.name), f.metadata["unit"], f.metadata["source"])
                for f in dataclasses.fields(self)]
        derived = (("M_c", "kg", "eq. 3.24"), ("M_p", "kg", "eq. 4.1"), ("l_p", "m", "eq. 4.2"),
                   ("J_zz_R", "kg m^2", "eq. 4.3"), ("J_xx", "kg m^2", "eq. 4.4"),
                   ("J_zz", "kg m^2", "eq. 4.5"), ("J_r", "kg m^2", "eq. 4.7"))
        rows += [(n, getattr(self, n), u, s + " (derived)") for n, u, s in derived]
        return rows


_POSITIVE = frozenset((
    "M", "m_quad", "m_rod", "g", "l", "r_w", "R_r", "tau", "K_V", "K_Q", "R_m", "V_quad", "u_max",
    "K_T", "K_Vw", "K_Qw", "R_mw", "V_bat", "u_w_max", "K_g", "eta_m", "eta_g", "a_H", "u_wg",
    "C_t", "u_nom"))
_NONNEG = frozenset((
    "m_w", "l_quad", "l_mot", "r_rod", "J_mbody", "J_quad_zz", "i_f", "K_d", "delta_T", "mu_rx",
    "mu_ry", "mu_rpsi", "u_dead", "J_m", "u_sign_offset", "wheel_ovality", "wheel_slew",
    "wheel_traction", "wheel_lag", "propeller_lag", "mast_flex_hz", "mast_flex_damping"))

MECHANISMS = ("wheel_slew", "wheel_traction", "wheel_lag", "propeller_lag", "mast_flex_hz",
              "mast_flex_damping")
"""The candidate mechanisms' parameters (a profile's ``[mechanisms]`` table); 0 is off (the
damping matters only with a bending mode)."""

PHYSICAL_RANGES = {"V_quad": (1.0, 50.0), "V_bat": (1.0, 50.0), "wheel_ovality": (0.0, 5.0)}
"""Bounds beyond positivity [V, V, N]: a battery of 1 to 50 V (Tables 4.4-4.5: a 4S and a 2S
LiPo, 14.8 and 7.4 V nominal), a wheel ovality force of at most 5 N (chapter 8's order of
magnitude is 0.3 N)."""
_UNITS = {"V_quad": "V", "V_bat": "V", "wheel_ovality": "N"}


@functools.cache
def _numeric_fields() -> tuple[dataclasses.Field, ...]:
    return tuple(f for f in dataclasses.fields(Params) if f.name not in ("rod_inertia", "name"))
