"""``--preview N``: the preview of ``lqg-preview`` (``controllers.preview``) on every command
whose ``--controller`` can choose it (``rada scenario``, ``rada sim``, ``rada sweep``, ``rada
compare``, ``rada design``, ``rada robot-emulator``, ``rada calibrate``) and on ``rada hardware``
(its robot names its controller, not its N); one validation and one error for all. The robot
holds N up to ``controllers.onboard.MAX_ONBOARD_PREVIEW`` (its 32 states): the commands that
make or fly the robot's controller refuse a longer one themselves."""

from __future__ import annotations

import argparse


def _preview(text: str) -> int:
    from controllers.preview import check_preview
    try:
        return check_preview(int(text))
    except ValueError:
        from controllers.preview import MAX_PREVIEW
        raise argparse.ArgumentTypeError(
            f"must be a whole number of periods in 0..{MAX_PREVIEW} (the step test's time "
            f"before its step), got {text!r}") from None


def add_preview_argument(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """Add ``--preview N`` (default ``controllers.registry.DEFAULT_PREVIEW``); ``help``: a
    command's own words for it."""
    from controllers.onboard import MAX_ONBOARD_PREVIEW
    from controllers.preview import MAX_PREVIEW
    from controllers.registry import DEFAULT_PREVIEW
    parser.add_argument("--preview", type=_preview, default=DEFAULT_PREVIEW, metavar="N",
                        help=help or (f"lqg-preview: the cart's velocity command is delayed N "
                                      f"periods and told to the pendulum's LQG ahead (default "
                                      f"{DEFAULT_PREVIEW}, 0..{MAX_PREVIEW}; the robot holds "
                                      f"0..{MAX_ONBOARD_PREVIEW}; the other controllers "
                                      f"ignore it)"))
