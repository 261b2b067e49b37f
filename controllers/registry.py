"""Every controller of the project by name: the only place a name becomes a controller.

The command line's choices, the console's dropdown, the telemetry's controller byte, the robot
emulator's onboard controllers, the shadow simulation and ``rada compare`` all read this table.

======================== ===================== ==== ===================================== =====
name                     label                 code thesis                                roles
======================== ===================== ==== ===================================== =====
``pid``                  PID                   1    the PID set, ch. 5, mixing eq. 5.1    all
``lqg``                  LQG                   2    the full-system LQG, ch. 6            all
``lqg-split``            LQG (subsystems)      3    pendulum + ground-robot LQGs, ch. 7.4 all
``lqg-pendulum-openloop`` LQG pendulum, open-  4    pendulum LQG, open-loop cart, 7.2.1   scenario,
                         loop cart                                                        shadow
``lqg-preview``          LQG (subsystems,      5    ch. 7.4 with the cart's command told  all
                         preview)                   N periods ahead, 8.1 (onboard: N <= 9)
======================== ===================== ==== ===================================== =====

Roles: ``console`` (the simulator console's dropdown), ``scenario`` (``rada scenario``, sweeps),
``onboard`` (what the robot emulator can fly), ``shadow`` (what the shadow simulation and
``rada compare`` can replay). Code 0 on the wire means "no controller" (:data:`NO_CONTROLLER`).
The design names of ``rada design`` are :data:`DESIGNS`.
"""

from __future__ import annotations

from dataclasses import dataclass

from controllers.mixing import Mixer, Mixing, OpenLoopWheel
from controllers.pid import PIDGains, PIDSet
from rada_model.parameters import Params

ROLES = ("console", "scenario", "onboard", "shadow")


@dataclass(frozen=True)
class ControllerInfo:
    """One row of the registry.

    Attributes
    ----------
    name : str
        The name every interface uses (``"lqg"``).
    label : str
        The console's label (``"LQG"``).
    code : int
        The telemetry's ``controller`` byte.
    summary : str
        What it is, with the thesis chapter.
    roles : tuple of str
        Where it is offered (:data:`ROLES`).
    """

    name: str
    label: str
    code: int
    summary: str
    roles: tuple[str, ...]


CONTROLLERS = (
    ControllerInfo("pid", "PID", 1, "the PID set of chapter 5 (Tables 5.1-5.3), mixing eq. 5.1",
                   ROLES),
    ControllerInfo("lqg", "LQG", 2, "the full-system LQG with integral tracking of chapter 6",
                   ROLES),
    ControllerInfo("lqg-split", "LQG (subsystems)", 3,
                   "the pendulum and ground-robot LQGs together, chapter 7.4", ROLES),
    ControllerInfo("lqg-pendulum-openloop", "LQG pendulum, open-loop cart", 4,
                   "the pendulum LQG with the open-loop wheel command 26880, chapter 7.2.1",
                   ("scenario", "shadow")),
    ControllerInfo("lqg-preview", "LQG (subsystems, preview)", 5,
                   "the subsystem LQGs with the cart's velocity command delayed N periods and "
                   "told to the pendulum's LQG ahead (the co-operative control of 8.1)",
                   ROLES),
)
NO_CONTROLLER = "none"
"""The name of code 0 (the robot runs no controller)."""
DESIGNS = ("pid", "lqg", "lqg-pendulum", "lqg-bot", "lqg-preview")
"""What ``rada design`` designs: the PID set, the full LQG, the two subsystem LQGs and the
preview controller (with ``--preview N``)."""

DEFAULT_PREVIEW = 0
"""``lqg-preview``'s preview without ``--preview`` [periods]: the N of ``rada study preview``
whose step test on the ideal plant has the smallest largest peak angle (docs/experiments.md;
a longer preview lowers the stopping peak but raises the accelerating one)."""

_BY_NAME = {c.name: c for c in CONTROLLERS}
_BY_CODE = {c.code: c for c in CONTROLLERS}
_BY_LABEL = {c.label: c for c in CONTROLLERS}


def names(role: str | None = None) -> tuple[str, ...]:
    """The controller names, in registry order, optionally only those with ``role``."""
    if role is not None and role not in ROLES:
        raise ValueError(f"unknown controller role {role!r}; choose one of {', '.join(ROLES)}")
    return tuple(c.name for c in CONTROLLERS if role is None or role in c.roles)


def info(name: str, role: str | None = None) -> ControllerInfo:
    """The registry row of ``name``.

    Raises
    ------
    ValueError
        For an unknown name, or one without ``role``.
    """
    c = _BY_NAME.get(name)
    if c is None or (role is not None and role not in c.roles):
        raise ValueError(f"unknown controller {name!r}; choose one of "
                         f"{', '.join(names(role))}")
    return c


def code_of(name: str) -> int:
    """The telemetry code of ``name`` (0 for :data:`NO_CONTROLLER`)."""
    return 0 if name == NO_CONTROLLER else info(name).code


def name_of_code(code: int) -> str:
    """The name of telemetry code ``code`` (:data:`NO_CONTROLLER` for 0).

    Raises
    ------
    ValueError
        For an unknown code.
    """
    if code == 0:
        return NO_CONTROLLER
    c = _BY_CODE.get(int(code))
    if c is None:
        raise ValueError(f"unknown controller code {code}")
    return c.name


def name_of_label(label: str) -> str:
    """The name of the console label ``label``."""
    try:
        return _BY_LABEL[label].name
    except KeyError:
        raise ValueError(f"unknown controller label {label!r}") from None


def presets(name: str) -> tuple[str, ...]:
    """The presets of ``controllers.weights.PRESETS`` that :func:`build` designs ``name`` from
    when it is given no weights (the files it reads)."""
    info(name)
    if name in ("pid", "lqg"):
        return (name,)
    if name == "lqg-pendulum-openloop":
        return ("lqg-pendulum",)
    return ("lqg-pendulum", "lqg-bot")


def build_mixer(params: Params, name: str) -> Mixer:
    """The mixing controller ``name`` uses, with the design model's ``u_nom`` and offset:
    eq. 5.1 for the PID set, eq. 3.37 at the measured yaw for the LQGs."""
    info(name)
    return Mixer.for_params(params, Mixing.ROBOT_FRAME if name == "pid" else Mixing.YAW)


def build(name: str, params: Params, data: dict | None = None, role: str | None = None,
          preview: int | None = None):
    """The runtime controller ``name`` designed on ``params``.

    Every runtime controller has ``step(state, y_ref, y) -> (state, U)``, ``initial_state()``,
    ``state_space()``, ``bumpless_state(...)``, its ``mixer`` (a :class:`Mixer` of ``params``)
    and its ``feedforward`` (``None`` or a callable on the references).

    Parameters
    ----------
    name : str
        A registry name.
    params : Params
        The design model (the robot's code is designed on the nominal Table 4.5).
    data : dict, optional
        LQG weights (``lqg``) or PID gains (``pid``) as mappings, default the thesis's;
        ``{"preview": N}`` for ``lqg-preview``.
    role : str, optional
        Refuse names without this role.
    preview : int
        ``lqg-preview``'s preview N [periods] (``controllers.preview``; default ``data``'s
        ``"preview"``, else :data:`DEFAULT_PREVIEW`); the others ignore it.

    Raises
    ------
    ValueError
        An unknown name, weights for a controller that takes none, or a refused design.
    """
    info(name, role)
    if name == "lqg-preview":
        from controllers.preview import build_preview
        extra = sorted(set(data or {}) - {"preview"})
        if extra:
            raise ValueError(f"lqg-preview takes only a preview, not {', '.join(extra)}")
        n = preview if preview is not None else (data or {}).get("preview", DEFAULT_PREVIEW)
        return build_preview(params, n, build_mixer(params, name))
    if data is not None and name not in ("pid", "lqg"):
        raise ValueError(f"controller {name} takes no weights or gains (the thesis's designs)")
    if name == "pid":
        gains = PIDGains.from_mapping(data) if data is not None else None
        return PIDSet.for_params(params, gains, mixer=build_mixer(params, name))
    from controllers import lqg  # python-control and scipy.signal: only when an LQG is built
    yaw_mixer = build_mixer(params, name)
    if name == "lqg":
        return lqg.runtime(lqg.design(params, "lqg", data), mixer=yaw_mixer)
    pendulum = lqg.design(params, "lqg-pendulum")
    if name == "lqg-pendulum-openloop":
        return lqg.runtime(pendulum, mixer=yaw_mixer, name=name,
                           feedforward=OpenLoopWheel(sign_offset=params.u_sign_offset))
    return lqg.runtime(pendulum, lqg.design(params, "lqg-bot"), mixer=yaw_mixer, name=name)
