"""What every ``reliefscan`` command shares: the exit-status contract and its one error
handler (:func:`run_command`), the common options, adding a subcommand (:func:`add_command`)
and running a module as its command (:func:`main_as`), the runtime's start, progress bars and
log lines, the Rerun recording's temporary file, and argparse types for numbers.

Exit status: 0 success, 2 bad input or usage (one-line reason on stderr), 1 unexpected internal
error, 130 Ctrl-C, 141 a closed stdout.  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

# Taichi prints a banner on import and may look for a newer version; a lab's
# scripts want neither.
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")

EXIT_OK, EXIT_INTERNAL, EXIT_INPUT, EXIT_INTERRUPTED, EXIT_BROKEN_PIPE = 0, 1, 2, 130, 141


def common_parser() -> argparse.ArgumentParser:
    """The options every subcommand takes (an argparse parent parser)."""
    from kernels.runtime import ARCHES

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--arch",
        choices=list(ARCHES),
        default=None,
        help="Taichi backend (default: $RELIEFSCAN_ARCH or cpu)",
    )
    common.add_argument(
        "--cache-dir",
        default=None,
        help="Taichi offline kernel cache folder (default: $RELIEFSCAN_CACHE_DIR "
        "or ~/.cache/reliefscan/taichi)",
    )
    common.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    common.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary")
    return common


class Progress:
    """tqdm bars per stage on a terminal, plain lines ("stage: i/n") when stderr is not a
    terminal (a log file), silent with --quiet.

    A stage ``"name: detail"`` (e.g. ``"ward alternation: psi 42.05"``) updates the bar of
    ``name`` and shows the detail beside it.
    """

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.bar = None
        self.desc = None
        self.tty = sys.stderr.isatty()

    def __call__(self, desc: str, done: int, total: int):
        if self.quiet:
            return
        name, _, detail = desc.partition(": ")
        if not self.tty:
            print(
                f"{name}: {done}/{total}" + (f" ({detail})" if detail else ""),
                file=sys.stderr,
                flush=True,
            )
            return
        from tqdm import tqdm

        if self.bar is None or name != self.desc:
            self.close()
            self.bar = tqdm(
                total=total,
                desc=name,
                unit="frame" if total > 1 else "step",
                leave=False,
                file=sys.stderr,
                dynamic_ncols=True,
            )
            self.desc = name
        if detail:
            self.bar.set_postfix_str(detail, refresh=False)
        self.bar.update(done - self.bar.n)

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def add_command(subparsers, name: str, common_parent, func, **kwargs) -> argparse.ArgumentParser:
    """Add the subcommand ``name``, run by ``func(args)``, to ``subparsers`` and return its
    parser.

    ``common_parent``: the parent parser of the options every subcommand takes
    (:func:`common_parser`), or None for a parser without them; ``kwargs`` (``help``,
    ``description``, ...) go to ``add_parser``.
    """
    parents = [common_parent] if common_parent is not None else []
    p = subparsers.add_parser(name, parents=parents, **kwargs)
    p.set_defaults(func=func)
    return p


def main_as(command: str, argv: list[str] | None = None) -> int:
    """``python -m scripts.MODULE [COMMAND] ...``: ``reliefscan COMMAND ...`` (``argv``, default
    ``sys.argv[1:]``, with ``command`` put first unless it is there), with
    :func:`scripts.cli.main`'s exit-status contract."""
    from scripts.cli import main as reliefscan

    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] != [command]:
        argv = [command, *argv]
    return reliefscan(argv)


def init_runtime(args, **options):
    """Start the Taichi runtime with the command's ``--arch`` and ``--cache-dir`` (their
    defaults on a parser without the common options); ``options`` (``kernel_profiler``) go to
    :func:`kernels.runtime.init`.  Returns its :class:`~kernels.runtime.RuntimeInfo`."""
    from kernels import runtime

    return runtime.init(
        getattr(args, "arch", None), cache_dir=getattr(args, "cache_dir", None), **options
    )


def stderr_log(quiet: bool):
    """A ``log(line)`` that prints the line to stderr (flushed), or does nothing with
    ``quiet``."""
    if quiet:
        return lambda line: None
    return lambda line: print(line, file=sys.stderr, flush=True)


def recorder(args):
    """The Rerun recorder of --rrd / --rerun-spawn, or None (recording off).

    The recording is written under a temporary name beside OUT (so that ``--rrd OUT/rec.rrd``
    works although OUT must be empty) and moved into place by :func:`finish_recording`
    only when the command succeeded; a failed run leaves no half recording.
    """
    rrd, spawn = getattr(args, "rrd", None), getattr(args, "rerun_spawn", False)
    if rrd is None and not spawn:
        return None
    from acquisition.export.recording import Recorder

    name = str(getattr(args, "scan", None) or getattr(args, "photos", ""))
    if rrd is None:
        return Recorder.spawn(name)
    out = Path(args.out).resolve()
    final = Path(rrd).resolve()
    where = out.parent if out in final.parents or final == out else final.parent
    where.mkdir(parents=True, exist_ok=True)
    args._rrd_tmp = where / f".{final.name}.{os.getpid()}.partial"
    args._rrd_final = final
    return Recorder.to_file(args._rrd_tmp, recording_name=name, spawn=spawn)


def check_rrd(args, inputs) -> None:
    """--rrd FILE (and its temporary sibling) must not touch an input; checked before work."""
    rrd = getattr(args, "rrd", None)
    if rrd is None:
        return
    from acquisition import safety

    safety.check_file_output(rrd, inputs, what="recording file")
    final = Path(rrd).resolve()
    out = Path(args.out).resolve()
    if not (out in final.parents or final == out):
        safety.check_file_output(
            final.parent / f".{final.name}.{os.getpid()}.partial",
            inputs,
            what="temporary recording file",
        )


def finish_recording(args, recorder, ok: bool) -> None:
    if recorder is None:
        return
    recorder.close()
    tmp = getattr(args, "_rrd_tmp", None)
    if tmp is None:
        return
    if ok:
        args._rrd_final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, args._rrd_final)
    else:
        Path(tmp).unlink(missing_ok=True)


def recording_args(p: argparse.ArgumentParser, spawn: bool = True) -> None:
    p.add_argument(
        "--rrd",
        type=Path,
        default=None,
        metavar="FILE",
        help="record the stages' images, maps, mesh and convergence series into a "
        "Rerun .rrd file (needs reliefscan[rerun])",
    )
    if spawn:
        p.add_argument(
            "--rerun-spawn",
            action="store_true",
            help="stream the same recording to a spawned Rerun viewer (best effort)",
        )


def number(kind, *, low=None, high=None, low_open=False, what="a number"):
    """An argparse type: a finite number of ``kind`` within [low, high] (low excluded with
    ``low_open``), refused with the usage message (exit 2) otherwise."""
    import math

    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if (
            not math.isfinite(v)
            or (low is not None and (v < low or (low_open and v == low)))
            or (high is not None and v > high)
        ):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return v

    return parse


POSITIVE = number(float, low=0.0, low_open=True, what="a number > 0")
NON_NEGATIVE = number(float, low=0.0, what="a number >= 0")
FRACTION = number(float, low=0.0, high=1.0, what="a number in [0, 1]")
FINITE = number(float, what="a finite number")
POSITIVE_INT = number(int, low=1, what="an integer >= 1")


def _pair(text: str, kind, expected: str) -> tuple:
    """``AxB`` as two numbers of ``kind``, refused as not ``expected`` (the form) otherwise."""
    try:
        a, b = (kind(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
    return a, b


def shape_arg(text: str) -> tuple[int, int]:
    """An argparse type: a frame size ``ROWSxCOLS`` of at least 8 x 8 pixels."""
    rows, cols = _pair(text, int, "ROWSxCOLS, e.g. 2048x2448")
    if rows < 8 or cols < 8:
        raise argparse.ArgumentTypeError(f"a frame of at least 8x8 pixels, got {text!r}")
    return rows, cols


def size_arg(text: str) -> tuple[float, float]:
    """An argparse type: a size ``WIDTHxHEIGHT`` in mm, both positive."""
    w, h = _pair(text, float, "WIDTHxHEIGHT in mm, e.g. 56x44")
    if not (w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"sizes must be positive, got {text!r}")
    return w, h


def memory_arg(text: str) -> int:
    from acquisition.errors import ReliefscanError
    from acquisition.reconstruction.preflight import parse_bytes

    try:
        return parse_bytes(text)
    except ReliefscanError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def preflight_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-memory",
        type=memory_arg,
        default=None,
        metavar="SIZE",
        help="refuse before the work when the estimated peak memory exceeds SIZE "
        "(e.g. 8G, 512M; powers of 1024); default: the memory available now",
    )
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="keep a result that is valid on less than checks.min_valid_fraction "
        "(default 50 %%) of the object instead of failing with exit status 2",
    )


def photometric_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--model",
        choices=["ward", "lambertian"],
        default="ward",
        help="photometric model: Lambertian start then Ward BRDF (default), or Lambertian only",
    )
    p.add_argument(
        "--ward-mode",
        choices=["per_pixel", "global"],
        default="per_pixel",
        help="per_pixel: per-pixel diffuse coefficient with a global lobe (default); "
        "global: one (rho_L, rho_s, beta) over the object, as the paper",
    )


def phase_args(p) -> None:
    """The structured-light phase options (issue 13) of reconstruct and calibrate."""
    from kernels.structured_light import DEFAULT_ESTIMATOR, ESTIMATORS

    p.add_argument(
        "--phase-estimator",
        choices=list(ESTIMATORS),
        default=DEFAULT_ESTIMATOR,
        help="fringe phase estimator: lsq (N-step least squares with the nominal step, "
        "the default; for four 90° steps the textbook 4-step formula), four_step, "
        "or carre (the paper's, for an unknown step; far less accurate with a "
        "nonlinear projector)",
    )
    p.add_argument(
        "--no-phase-compensation",
        action="store_true",
        help="do not remove the phase error that the reference plane shows as a "
        "function of the wrapped phase (a nonlinear projector's ripple)",
    )
    p.add_argument(
        "--coarse-fallback",
        type=int,
        metavar="N",
        default=2,
        help="where an azimuth's finest fringes are unmodulated (blurred away on a steep "
        "flank), take its height from a coarser period, at most N periods coarser "
        "(default 2; 0: the finest period or a hole)",
    )


PATH_ERRORS = (
    FileNotFoundError,
    NotADirectoryError,
    IsADirectoryError,
    PermissionError,
    FileExistsError,
)
"""OS errors about a path the user gave: bad input (exit 2), reported with the path."""


def error_message(exc: BaseException) -> str:
    """The one-line reason of a bad-input error (an OS error with its path)."""
    if isinstance(exc, OSError) and exc.filename is not None:
        where = os.fsdecode(exc.filename)
        if exc.filename2 is not None:
            where = f"{where} -> {os.fsdecode(exc.filename2)}"
        return f"{where}: {exc.strerror or type(exc).__name__}"
    text = str(exc)
    return text.splitlines()[0] if text else type(exc).__name__


def run_command(args) -> int:
    """Run ``args.func(args)`` with reliefscan's exit-status contract.

    0 success; 2 bad input or usage: a :class:`~acquisition.errors.ReliefscanError` (every
    error a user can cause derives from it) or an OS error about a path (missing, not a
    folder, a folder, permission denied), printed as one line naming the file or field;
    1 anything else, an internal error (a bug: please report it), printed with its type and
    "rerun with --debug"; 130 Ctrl-C.  ``--debug`` re-raises with the traceback.
    """
    from acquisition.errors import ReliefscanError

    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("reliefscan: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ReliefscanError, *PATH_ERRORS) as exc:
        if getattr(args, "debug", False):
            raise
        print(f"reliefscan: error: {error_message(exc)}", file=sys.stderr)
        return EXIT_INPUT
    except BrokenPipeError:  # the reader of stdout went away (`| head`): not our error
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except Exception as exc:  # noqa: BLE001 - every other exception is ours
        if getattr(args, "debug", False):
            raise
        text = " ".join(str(exc).split())
        print(
            f"reliefscan: internal error: {type(exc).__name__}: {text[:500]} (rerun with "
            "--debug for the traceback, and please report it)",
            file=sys.stderr,
        )
        return EXIT_INTERNAL
