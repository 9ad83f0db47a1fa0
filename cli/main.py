"""The `silkjax` command.

Every command imports JAX and the kernels lazily, inside the command, so ``silkjax --help``
answers at once. Errors in users' data end the command with one sentence naming the file and
what to fix, and a non-zero exit status (2 for usage, 1 for data).
"""

from __future__ import annotations

import argparse
import sys

# check_out_dir: re-exported for older imports
from silkjax_cli.common import CLIError, Interrupted, check_out_dir  # noqa: F401


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        __version__ = version("silkjax")
    except PackageNotFoundError:
        __version__ = "unknown"
    p = argparse.ArgumentParser(
        prog="silkjax",
        description="Measure and reproduce the appearance of silk: spectral calibration of a "
        "two-shot six-band camera, reflection-model fitting, photometric stereo.",
    )
    p.add_argument("--version", action="version", version=f"silkjax {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    from silkjax_cli import cmd_capture, cmd_example, cmd_fit, cmd_normals, cmd_render, cmd_spectra

    cmd_spectra.register(sub)
    cmd_normals.register(sub)
    cmd_fit.register(sub)
    cmd_render.register(sub)
    cmd_capture.register(sub)
    from silkjax_cli import cmd_camera

    cmd_camera.register(sub)
    cmd_fit.register_bench(sub)
    cmd_example.register(sub)
    return p


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


class _Retry(Exception):
    pass


def _retry(message: str) -> None:
    raise _Retry(message)


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """``parser.parse_args``, but an unknown option is reported as such even when a required
    option is missing too (argparse checks required options first, so a typo such as ``--otu``
    for ``--out`` would read "the following arguments are required: --out")."""
    argv = sys.argv[1:] if argv is None else list(argv)
    subs = _subparsers(parser)
    if not any(a in ("-h", "--help", "--version") for a in argv):
        # a silent first pass without required options finds the unknown ones
        required = [
            a for sp in subs.values() for a in sp._actions if a.required and a.option_strings
        ]
        parsers = [parser, *subs.values()]
        for a in required:
            a.required = False
        for p in parsers:
            p.error = _retry  # any other error: left to the real pass below, with its usage
        try:
            ns, extra = parser.parse_known_args(argv)
        except _Retry:
            ns, extra = None, []
        finally:
            for a in required:
                a.required = True
            for p in parsers:
                del p.error
        if extra:
            sp = subs.get(getattr(ns, "command", None) or "", parser)
            sp.error(f"unrecognized arguments: {' '.join(extra)}")
    return parser.parse_args(argv)


def os_error_message(e: OSError) -> str:
    """One line for an ``OSError``: the file it names and the system's reason."""
    if e.filename is not None and e.strerror:
        other = f" -> {e.filename2}" if e.filename2 is not None else ""
        return f"{e.filename}{other}: {e.strerror}"
    return str(e) or type(e).__name__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parse(parser, argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from silkjax_cli.xla import tune_xla

    tune_xla()  # persistent compilation cache (no XLA flags); before the command imports JAX
    from silkjax.pipeline.errors import PipelineError

    try:
        return int(args.func(args) or 0)
    except CLIError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except RuntimeError as e:  # rig errors (SessionError, GrblError, …) carry their sentence
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except PipelineError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except FileExistsError as e:
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # DataError and kernel argument errors name the file or argument
        print(f"silkjax {args.command}: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # the system refused a read or a write: permission, full disk, ...
        print(f"silkjax {args.command}: error: {os_error_message(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as e:
        if not isinstance(e, Interrupted):  # else the command has said what to do next
            print(f"silkjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
