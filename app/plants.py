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


