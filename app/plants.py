"""The simulated plant of every command: ``--profile NAME|FILE.toml`` and the console's choice.

A profile (``rada_model.profiles``, ``docs/profiles.md``) says what a robot is made of. The
controller is always designed on the nominal model (``--params``, Table 4.5 by default), as the
robot's code was; ``--profile`` changes only the plant it flies, so the gap between the design
model and the robot shows. Without ``--profile`` the plant is the design model itself (as
before profiles existed).
"""

from __future__ import annotations

import argparse
import dataclasses

from rada_model.parameters import Params
from rada_model.profiles import PROFILE_NAMES, Profile, load_profile, profile_of_params
from rada_model.simulator import CAMERA_NOISE_TYPICAL, CameraConfig

PROFILE_HELP = ("the simulated plant: ideal (the thesis's model), reality (the model fitted to "
                "the thesis's real-robot step tests, judged by what it predicts: "
                "docs/reality.md) or a profile FILE.toml (docs/profiles.md); the controller "
                "is still designed on --params")


def add_profile_argument(parser: argparse.ArgumentParser, help: str = PROFILE_HELP,
                         default: str | None = None) -> None:
    """Add ``--profile NAME|FILE.toml`` to ``parser`` (checked when loaded, not by argparse)."""
    from app.argtypes import ProfileArg
    parser.add_argument("--profile", default=default, metavar="NAME|FILE.toml", type=ProfileArg(),
                        help=help)


def plant_profile(value: str | None) -> Profile | None:
    """The profile a ``--profile`` value names, or ``None`` without one.

    Raises
    ------
    ValueError
        An unknown name or a bad file: one line naming the key.
    """
    return None if value is None else load_profile(value)


def scenario_camera(profile: Profile | None, noise: bool) -> CameraConfig:
    """The camera of ``rada scenario``: the profile's (its noise and delay), with ``--noise``
    the typical noise where the profile (or the ideal camera without one) has none."""
    cam = profile.camera if profile is not None else CameraConfig()
    if noise and not any(cam.noise_std):
        cam = dataclasses.replace(cam, noise_std=CAMERA_NOISE_TYPICAL)
    return cam


def add_camera_link_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--camera-loss P`` and ``--camera-burst L`` (the camera link's packet loss,
    ``rada_model.camera_link``; they override a profile's ``[camera]`` loss and burst)."""
    parser.add_argument("--camera-loss", type=loss_arg, metavar="P",
                        help="probability in [0, 1) that a camera packet is lost (the LQG's "
                             "estimator predicts, the PID set holds the last measurement)")
    parser.add_argument("--camera-burst", type=burst_arg, metavar="L",
                        help="mean length of a burst of lost packets [periods] >= 1 "
                             "(Gilbert-Elliott channel); default: independent losses")


def _float(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}, got {text!r}") from None


def loss_arg(text: str) -> float:
    """The argparse type of a camera loss rate (``--camera-loss``, ``rada study --losses``)."""
    from rada_model.camera_link import check_link
    try:
        return check_link(_float(text, "loss must be a probability in [0, 1)"), None)[0]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("camera ")) from None


def burst_arg(text: str) -> float:
    """The argparse type of a mean burst length (``--camera-burst``, ``rada study --bursts``)."""
    from rada_model.camera_link import check_link
    try:
        return check_link(0.0, _float(text, "burst must be a mean burst length >= 1 "
                                           "period"))[1]
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("camera ")) from None


def with_camera_link(camera: CameraConfig, args: argparse.Namespace) -> CameraConfig:
    """``camera`` with ``--camera-loss`` and ``--camera-burst`` where given (checked)."""
    loss, burst = getattr(args, "camera_loss", None), getattr(args, "camera_burst", None)
    if loss is None and burst is None:
        return camera
    camera = dataclasses.replace(camera, loss=camera.loss if loss is None else loss,
                                 burst=camera.burst if burst is None else burst)
    return camera.validate()


def plant_choices(design: Params, profile: Profile | None) -> tuple[dict[str, Profile], str]:
    """The console's "Plant" choices and the one to start with.

    The built-in profiles, the ``--profile`` file if one is given (under its name), and, when
    no profile is given and the design model is not the ideal profile's plant, the design
    model itself as ``model (NAME)``.

    Returns
    -------
    choices : dict
        ``{label: Profile}`` in menu order.
    initial : str
        The label of the plant to start with.
    """
    choices = {name: load_profile(name) for name in PROFILE_NAMES}
    if profile is not None:
        label = profile.name
        if label in choices and choices[label] != profile:
            label = f"{profile.name} ({profile.source})"
        choices.setdefault(label, profile)
        return choices, label
    if choices["ideal"].params == design.validate():
        return choices, "ideal"
    label = f"model ({design.name})"
    choices[label] = profile_of_params(design, label)
    return choices, label


