"""What the commands of ``rada`` share: the argparse types (each turns a bad value into
argparse's one-line error, exit 2, naming what was wrong), the types of the files a command
reads and writes (:class:`FileArg`: ``app.cli`` checks them all with :mod:`app.filecheck`
before the command runs), the flag groups several commands take, and the one-line usage error
a command raises itself."""

from __future__ import annotations

import argparse
import math


def _number(text: str, kind, what: str):
    try:
        return kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None


def positive_float(text: str) -> float:
    """A finite number > 0."""
    v = _number(text, float, "a number")
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


def positive_int(text: str) -> int:
    """A whole number >= 1."""
    v = _number(text, int, "a whole number")
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def at_most(kind, limit, why: str):
    """``positive_int`` or ``positive_float`` bounded by ``limit`` (``why`` says what the bound
    is for, in the one-line refusal)."""
    def parse(text: str):
        v = kind(text)
        if v > limit:
            raise argparse.ArgumentTypeError(f"at most {limit:,} ({why}), got {text}")
        return v
    parse.__name__ = kind.__name__
    return parse


def seed(text: str) -> int:
    """A seed in [0, 2**63)."""
    v = _number(text, int, "a whole number")
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**63), got {v}")
    return v


def port(text: str) -> int:
    """A port number 0..65535 (0: the system picks one)."""
    v = _number(text, int, "a port number")
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {v}")
    return v


def split(text: str):
    """A ``--record-split`` value (``app.record.sets.parse_split``)."""
    from app.record.sets import parse_split
    try:
        return parse_split(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix("--record-split ")) from None


# ---------------------------------------------------------------------------- files
class FileArg:
    """The argparse ``type`` of a file a command reads (``role="in"``) or writes (``"out"``).

    The value is kept as given; :func:`check_files` (called by ``app.cli`` once the command
    line is parsed) checks every input (a regular file of at most ``app.filecheck.LIMITS
    [kind]`` bytes, never opened) and every output (its folder writable, not an input, not
    another output), one line naming the flag and the file, before the command runs.

    Parameters
    ----------
    role : {'in', 'out'}
    what : str
        What the file is, in the messages (``"weights file"``).
    kind : str, optional
        An input's kind (``toml``, ``key``, ``csv``, ``parquet``, ``rrd``): its size bound.
    """

    def __init__(self, role: str, what: str, kind: str | None = None) -> None:
        self.role, self.what, self.kind = role, what, kind
        self.__name__ = what  # argparse names a type by it

    def __call__(self, text: str) -> str:
        return text

    def paths(self, value: str, args: argparse.Namespace) -> list[str]:
        """The files ``value`` stands for (none: a value that names no file)."""
        return [value]

    def limit(self, path: str) -> int | None:
        from app.filecheck import LIMITS
        return LIMITS.get(self.kind) if self.kind else None


def input_file(what: str, kind: str = "toml") -> FileArg:
    """A file the command reads (``kind``: its size bound, ``app.filecheck.LIMITS``)."""
    return FileArg("in", what, kind)


def output_file(what: str) -> FileArg:
    """A file the command writes."""
    return FileArg("out", what)


class ProfileArg(FileArg):
    """``--profile NAME|FILE.toml``: a file unless it is a built-in name
    (``rada_model.profiles.load_profile``'s rule)."""

    def __init__(self) -> None:
        super().__init__("in", "profile", "toml")

    def paths(self, value, args):
        is_file = value.lower().endswith(".toml") or "/" in value or "\\" in value
        return [value] if is_file else []


class MocapArg(FileArg):
    """``--mocap TYPE[:HOST]``: the file of ``replay:FILE.csv|FILE.rrd``."""

    def __init__(self) -> None:
        super().__init__("in", "motion-capture replay file")

    def paths(self, value, args):
        kind, _, rest = value.strip().partition(":")
        return [rest.strip()] if kind.strip().lower() == "replay" and rest.strip() else []

    def limit(self, path):
        from app.filecheck import LIMITS
        return LIMITS["csv"] if path.lower().endswith(".csv") else None


class ReplayArg(FileArg):
    """``--replay FILE.parquet:K``: the results file."""

    def __init__(self) -> None:
        super().__init__("in", "results file", "parquet")

    def paths(self, value, args):
        path, sep, _ = value.rpartition(":")
        return [path] if sep and path else []


class RecordingsArg(FileArg):
    """A recording or log to read: a file (``.rrd``; ``.csv`` where ``csv`` is set), or the
    base name of a split set, which stands for its parts (``app.record.sets``). A name that is
    neither is left to the command, which says so in its own words."""

    def __init__(self, what: str = "recording", csv: bool = False) -> None:
        super().__init__("in", what, "rrd")
        self.csv = csv

    def paths(self, value, args):
        from app.record.sets import recording_files
        try:
            return recording_files(value)
        except ValueError:
            return []

    def limit(self, path):
        from app.filecheck import LIMITS
        return LIMITS["csv"] if self.csv and path.lower().endswith(".csv") else None


class RecordArg(FileArg):
    """``--record FILE.rrd``: the file, and with ``--record-split`` the parts an earlier set
    of that name left (the recorder removes them first)."""

    def __init__(self) -> None:
        super().__init__("out", "recording")

    def paths(self, value, args):
        if getattr(args, "record_split", None) is None:
            return [value]
        from app.record.sets import part_path, parts_of
        return [value, part_path(value, 1), *[p for p in parts_of(value)
                                              if p != part_path(value, 1)]]


def file_arguments(parser: argparse.ArgumentParser) -> list[tuple[str, str, FileArg]]:
    """(dest, flag as the user writes it, type) of every :class:`FileArg` argument of
    ``parser``."""
    out = []
    for action in parser._actions:  # argparse keeps a parser's arguments only there
        if isinstance(action.type, FileArg):
            flag = action.option_strings[-1] if action.option_strings else (
                action.metavar or action.dest)
            out.append((action.dest, flag, action.type))
    return out


def check_files(args: argparse.Namespace, arguments, extra=None) -> None:
    """Check the files of a parsed command line before the command runs (``app.filecheck``):
    every input a regular file of a sane size, every output writable and none an input.

    Parameters
    ----------
    args : argparse.Namespace
    arguments : list
        :func:`file_arguments` of the command's parser.
    extra : callable, optional
        The command's ``files(args) -> (inputs, outputs)``: files it derives from the others
        (``app.filecheck.Named``), e.g. ``rada compare``'s default recording.

    Raises
    ------
    ValueError
        One line naming the flag and the file.
    """
    from app.filecheck import Named, check, check_input
    inputs, outputs = [], []
    for dest, flag, kind in arguments:
        value = getattr(args, dest, None)
        if value is None:
            continue
        for v in value if isinstance(value, list) else [value]:
            for path in kind.paths(str(v), args):
                named = Named(flag, path, kind.what)
                if kind.role == "in":
                    try:
                        check_input(path, kind.what, kind.limit(path))
                    except ValueError as e:
                        raise ValueError(f"{flag}: {e}" if flag.startswith("-") else str(e)
                                         ) from None
                    inputs.append(named)
                else:
                    outputs.append(named)
    if extra is not None:
        more_in, more_out = extra(args)
        inputs += more_in
        outputs += more_out
    check(inputs, outputs)


# ---------------------------------------------------------------------------- listening
RESOLVE_TIMEOUT_S = 5.0
"""How long the name of ``--host`` may take to resolve [s]."""


def resolve(host: str, port: int, flag: str, kind: int, to: str = "") -> list:
    """``socket.getaddrinfo(host, port, type=kind)``, bounded by :data:`RESOLVE_TIMEOUT_S`
    (a resolver that hangs would hang the command before it could say anything).

    Raises
    ------
    ValueError
        One line naming ``flag`` and ``host`` (``to``: what it should resolve to).
    """
    import socket
    import threading
    answer: list = []

    def lookup() -> None:
        try:
            answer.append(socket.getaddrinfo(host, port, type=kind))
        except (OSError, UnicodeError) as e:
            answer.append(e)

    worker = threading.Thread(target=lookup, name="rada-resolve", daemon=True)
    worker.start()
    worker.join(RESOLVE_TIMEOUT_S)
    if not answer:
        raise ValueError(f"{flag} {host} does not resolve{to} (no answer within "
                         f"{RESOLVE_TIMEOUT_S:g} s)")
    if isinstance(answer[0], Exception):
        e = answer[0]
        raise ValueError(f"{flag} {host} does not resolve{to} "
                         f"({getattr(e, 'strerror', None) or e})")
    return answer[0]


def check_listen(host: str, port: int, flag: str = "--host",
                 port_flag: str = "--port") -> None:
    """Refuse, before anything starts, a console that could not listen where it is told:
    ``host`` must resolve (within :data:`RESOLVE_TIMEOUT_S`) to addresses of this machine,
    and ``port`` (0: any free one) must be free on each of them.

    viser's server thread dies on an address that is not the machine's (``--host 8.8.8.8``)
    and the console would wait for it for ever; and on a taken port viser silently serves the
    next one. A socket bound here (with ``SO_REUSEADDR``, as viser's is, so a port a console
    just left in ``TIME_WAIT`` is free) says either at once.

    Raises
    ------
    ValueError
        One line naming the flag and the value.
    """
    import errno
    import socket
    infos = resolve(host, port, flag, socket.SOCK_STREAM, " to an address of this machine")
    for family, kind, proto, _, addr in {a[:4] + (a[4][:2],) for a in infos}:
        with socket.socket(family, kind, proto) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                sock.bind(addr)
            except OSError as e:
                if e.errno == errno.EADDRINUSE:
                    raise ValueError(f"{port_flag} {port} is taken on {addr[0]} (another "
                                     f"console or program listens there): choose another "
                                     f"port, or {port_flag} 0 for any free one") from None
                if e.errno == errno.EADDRNOTAVAIL:
                    raise ValueError(f"{flag} {host}: {addr[0]} is not an address of this "
                                     "machine (use 127.0.0.1, or one of its own interfaces)"
                                     ) from None
                raise ValueError(f"cannot listen on {addr[0]}:{port}: {e.strerror or e}"
                                 ) from None


# ---------------------------------------------------------------------------- shared flags
class UsageError(Exception):
    """A user mistake a command reports itself: printed as one line, exit code 2."""


def add_params_arguments(parser: argparse.ArgumentParser, rod: bool = True) -> None:
    """``--params`` (the design model) and, with ``rod``, ``--rod-inertia``."""
    from rada_model.parameter_sets import PARAM_SETS
    parser.add_argument("--params", choices=PARAM_SETS, default="table-4.5",
                        help="parameter set (default table-4.5, the thesis's designs)")
    if rod:
        parser.add_argument("--rod-inertia", choices=("printed", "physical"), default="printed",
                            help="rod term of eq. 4.4 (docs/model-notes.md)")


def add_record_arguments(parser: argparse.ArgumentParser) -> None:
    """``--record FILE.rrd`` and ``--record-split DURATION|SIZE`` of the consoles."""
    from app.record.sets import SPLIT_HELP
    parser.add_argument("--record", metavar="FILE.rrd", type=RecordArg(),
                        help="write a Rerun recording (its footer added when the session "
                             "ends; check it with rada verify FILE.rrd)")
    parser.add_argument("--record-split", type=split, metavar="DURATION|SIZE",
                        help=f"with --record: {SPLIT_HELP}; an earlier set of that name is "
                             "replaced")


def add_teleop_argument(parser: argparse.ArgumentParser) -> None:
    """``--teleop FILE.toml`` of the consoles: the keyboard's and gamepad's settings."""
    parser.add_argument("--teleop", metavar="FILE.toml",
                        type=input_file("teleop settings file"),
                        help="the keyboard's and gamepad's settings (enable and turbo "
                             "buttons, axes, scales, dead band; teleop_twist_joy's names: "
                             "docs/architecture.md, The deadman)")


def teleop_settings(args: argparse.Namespace):
    """The settings of ``--teleop FILE.toml`` (``None`` without; ``app.console.drive``): a bad
    file is one line, before anything starts."""
    path = getattr(args, "teleop", None)
    if not path:
        return None
    from app.console.drive import read_drive_config
    return read_drive_config(path)


def print_json(obj) -> None:
    """One JSON object on stdout (no NaN: a command's JSON is strict)."""
    import json
    print(json.dumps(obj, allow_nan=False))


def read_toml(path, controller: str | None = None):
    """A weights or gains file (``controllers.weights.read_toml``), checked
    (``controllers.weights.check_data``: for ``controller``, if given), or ``None`` without
    one. A bad file is one line naming the file and the key."""
    if path is None:
        return None
    from controllers.weights import check_data
    from controllers.weights import read_toml as read
    data = read(path)
    try:
        return check_data(data, controller)
    except ValueError as e:
        raise ValueError(f"weights file {path}: {e}") from None
