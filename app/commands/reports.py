"""What the command line prints: designs, linearisations and step tests as JSON objects and as
aligned text for the terminal (the ``rada`` sub-commands only parse, call these, and print)."""

from __future__ import annotations

import numpy as np

from controllers import lqg, registry
from controllers.metrics import METRIC_KEYS, METRIC_UNITS
from controllers.pid import LOOPS, PIDGains, PIDSet
from rada_model.linearize import LinearModel, linearize
from rada_model.names import INPUT_NAMES, OUTPUT_NAMES, REF_NAMES
from rada_model.parameters import Params


def format_matrix(name: str, M, row_names=None, col_names=None, width: int = 12) -> str:
    """A labelled, aligned matrix for the terminal."""
    M = np.atleast_2d(np.asarray(M, dtype=float))
    rows = row_names or [str(i) for i in range(M.shape[0])]
    cols = col_names or [str(j) for j in range(M.shape[1])]
    rw = max([len(r) for r in rows] + [4])

    def cell(v):
        if v == 0.0:
            return "0".rjust(width)
        a = abs(v)
        s = f"{v:.4e}" if (a < 1e-3 or a >= 1e5) else f"{v:.5g}"
        return s.rjust(width)

    out = [f"{name} ({M.shape[0]}x{M.shape[1]})",
           " " * rw + " " + "".join(c[:width - 1].rjust(width) for c in cols)]
    for r, row in zip(rows, M, strict=False):
        out.append(r.ljust(rw) + " " + "".join(cell(v) for v in row))
    return "\n".join(out)


def poles_text(poles) -> str:
    """Poles, largest |z| first, as ``re+imj``."""
    p = sorted(np.asarray(poles, dtype=complex), key=lambda z: -abs(z))
    return ", ".join(f"{z.real:.5f}{z.imag:+.5f}j" if abs(z.imag) > 1e-9 else f"{z.real:.5f}"
                     for z in p)


def linearization_text(lm: LinearModel, params: Params) -> str:
    """``rada linearize`` without ``--json``."""
    parts = [f"RADA linearisation about eq. 6.5, parameters {params.name}, subsystem "
             f"{lm.subsystem}",
             f"u_nom = {lm.u_nom:.4f}   G_B = 1/min(max|B|) = {lm.G_B:.4f} (eq. 6.13)", ""]
    s, u, w, y = list(lm.states), list(lm.inputs), list(lm.disturbances), list(lm.outputs)
    parts += [format_matrix("A", lm.A, s, s), "", format_matrix("B", lm.B, s, u), "",
              format_matrix("W", lm.W, s, w), "", format_matrix("C", lm.C, y, s), "",
              format_matrix("D_U", lm.D_U, y, u), "", format_matrix("D_w", lm.D_w, y, w)]
    return "\n".join(parts)


def design_report(controller: str, params: Params, data: dict | None = None
                  ) -> tuple[dict, str, dict]:
    """(JSON object, readable text, C++ export arguments) of ``rada design``.

    Parameters
    ----------
    controller : str
        One of ``registry.DESIGNS``.
    params : Params
    data : dict, optional
        Weights (LQG designs) or gains (``pid``).
    """
    if controller not in registry.DESIGNS:
        raise ValueError(f"unknown design {controller!r}; choose one of "
                         f"{', '.join(registry.DESIGNS)}")
    if controller == "pid":
        return _pid_report(params, data)
    if controller == "lqg-preview":
        return _preview_report(params, data)
    d = lqg.design(params, controller, data)
    obj = d.to_json()
    s, i, o = list(d.states), list(d.inputs), list(d.outputs)
    text = "\n".join([
        f"RADA {controller} design (eq. 6.21), Ts = {d.Ts:g} s, G_B = {d.G_B:.4f}, "
        f"designed in {d.design_time_s * 1e3:.2f} ms", "",
        format_matrix("A_lqg", d.A_lqg, s, s), "", format_matrix("B_lqg", d.B_lqg, s, i), "",
        format_matrix("C_lqg", d.C_lqg, o, s), "", format_matrix("D_lqg", d.D_lqg, o, i), "",
        f"regulator poles: {poles_text(d.poles_reg)}",
        f"estimator poles: {poles_text(d.poles_est)}",
        f"closed loop: largest |z| = {d.max_pole:.5f}"])
    return obj, text, dict(A=d.A_lqg, B=d.B_lqg, C=d.C_lqg, D=d.D_lqg, Ts=d.Ts, states=s,
                           inputs=i, outputs=o)


def _preview_report(params: Params, data: dict | None) -> tuple[dict, str, dict]:
    """``lqg-preview`` (``data``: ``{"preview": N}``): its state space on [Y_ref; Y] -> U with
    the robot's state roles (the blob's: estimates, integrators, the delay lines' held
    commands) and the closed loop's poles on the full linear model."""
    from controllers.onboard import roles_of
    from rada_model.names import LIN_STATE_NAMES
    rt = registry.build("lqg-preview", params, data)
    A, B, C, D = rt.state_space()
    states = [""] * rt.n_states
    for zi, xi in rt.estimate_index:
        states[zi] = f"{LIN_STATE_NAMES[xi]}_hat"
    for zi, yi in rt.integrator_index:
        states[zi] = f"int_{OUTPUT_NAMES[yi]}"
    for k, (zi, j) in enumerate(rt.held_index):  # slot k // 2 holds the command of k - 1 - slot
        states[zi] = f"{INPUT_NAMES[j]}[k-{k // 2 + 1}]"
    inputs = REF_NAMES + OUTPUT_NAMES
    poles = lqg.plant_loop_poles(linearize(params, "full"), A, B, C, D, rt.Ts)
    roles = list(roles_of(rt))
    obj = {"controller": "lqg-preview", "preview": rt.preview, "Ts": rt.Ts, "G_B": None,
           "A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D.tolist(),
           "states": states, "inputs": list(inputs), "outputs": list(INPUT_NAMES),
           "roles": roles, "poles": lqg.pole_list(poles)}
    text = "\n".join([
        f"RADA lqg-preview design (ch. 7.4 with the wheels' command delayed {rt.preview} "
        f"periods and told to the pendulum's LQG ahead, 8.1), Ts = {rt.Ts:g} s, "
        f"{rt.n_states} states ({len(rt.held_index)} held commands)", "",
        format_matrix("A", A, states, states), "", format_matrix("B", B, states, list(inputs)),
        "", format_matrix("C", C, list(INPUT_NAMES), states), "",
        format_matrix("D", D, list(INPUT_NAMES), list(inputs)), "",
        f"closed loop (full linear model): largest |z| = {max(abs(poles)):.5f}",
        "  " + poles_text(poles)])
    return obj, text, dict(A=A, B=B, C=C, D=D, Ts=rt.Ts, states=states, inputs=inputs,
                           outputs=INPUT_NAMES)


def _pid_report(params: Params, data: dict | None) -> tuple[dict, str, dict]:
    gains = PIDGains.from_mapping(data) if data is not None else None
    pid = PIDSet.for_params(params, gains)
    A, B, C, D = pid.state_space()
    poles = lqg.plant_loop_poles(linearize(params), A, B, C, D, pid.Ts)
    states = tuple(f"{k}_{n}" for n in LOOPS for k in ("int", "filt"))
    inputs = REF_NAMES + OUTPUT_NAMES
    obj = {"controller": "pid", "Ts": pid.Ts, "G_B": None, "A": A.tolist(),
           "B": B.tolist(), "C": C.tolist(), "D": D.tolist(), "states": list(states),
           "inputs": list(inputs), "outputs": list(INPUT_NAMES),
           "poles": lqg.pole_list(poles), "discretization": pid.discretization,
           "gains": pid.gains.as_mapping(),
           "note": "state space exact at yaw 0 (velocity loops run in the robot frame)"}
    largest = max(abs(complex(*z)) for z in obj["poles"])
    text = "\n".join([
        f"RADA PID set (Tables 5.1-5.3), {pid.discretization} at {1 / pid.Ts:g} Hz, "
        f"mixing eq. 5.1", "",
        "\n".join(f"  {n:<6} P={g['P']:<9g} I={g['I']:<9g} D={g['D']:<9g} N={g['N']:g}"
                  for n, g in pid.gains.as_mapping().items()), "",
        format_matrix("A", A, list(states), list(states)), "",
        format_matrix("B", B, list(states), list(inputs)), "",
        format_matrix("C", C, list(INPUT_NAMES), list(states)), "",
        format_matrix("D", D, list(INPUT_NAMES), list(inputs)), "",
        f"closed-loop poles (linear plant, largest |z| = {largest:.5f}):",
        "  " + poles_text(poles)])
    return obj, text, dict(A=A, B=B, C=C, D=D, Ts=pid.Ts, states=states, inputs=inputs,
                           outputs=INPUT_NAMES)


THESIS_SAYS = {
    "lqg-split": "cart faster than full LQG, slower than PID, overshoots; rejection faster "
                 "than PID, slower than full LQG; peak worse than both (7.4)",
    "lqg-pendulum-openloop": "rejection faster than PID, slower than full LQG; peak larger "
                             "than both (7.2.1)",
}
"""The thesis's qualitative findings for the subsystem controllers' real-robot tests."""


def _num(v, unit: str) -> str:
    if v is None:
        return "never"
    return f"{v:.3f}" if unit != "deg" else f"{v:.2f}"


def scenario_text(result, params: Params, thesis: dict, section: str | None,
                  plant_name: str | None = None) -> str:
    """``rada scenario`` without ``--json``: our metrics, beside the thesis's real-robot
    figures where the thesis prints them (``thesis``: {metric: value})."""
    plant = f", plant {plant_name}" if plant_name else ""
    lines = [f"RADA step test: {result.controller}, {result.axis} axis, 0 -> 0.35 -> 0 m/s "
             f"(design model {params.name}{plant}); run {result.status}", ""]
    if thesis:
        lines.append(f"  {'metric':<16}{'simulated':>11}{'real robot':>12}  unit   "
                     f"(real robot: thesis {section})")
    for k in METRIC_KEYS:
        unit = METRIC_UNITS[k]
        real = f"{thesis[k]:>12g}" if k in thesis else " " * 12
        lines.append(f"  {k:<16}{_num(result.metrics[k], unit):>11}"
                     f"{real if thesis else ''}  {unit}")
    if result.controller in THESIS_SAYS:
        lines += ["", f"  thesis, on the real robot: {THESIS_SAYS[result.controller]}"]
    return "\n".join(lines)
