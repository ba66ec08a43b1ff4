"""The ``mocha`` command line: one entry point, one module per subcommand in ``mocha_mvs.commands``.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``
and imports its heavy dependencies inside ``run`` so that ``mocha --help`` stays fast. User errors
(:class:`mocha_mvs.errors.MochaError`) print one line and exit with status 2, without a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mocha_mvs.errors import MochaError

__all__ = ["main", "COMMANDS"]

# Subcommand name -> module in mocha_mvs.commands. The order is the order of `mocha --help`.
COMMANDS: dict[str, str] = {
    "check": "check",
    "fuse": "fuse",
    "stereo": "stereo",
    "mvs": "mvs",
    "convert": "convert",
    "eval-dtu": "eval_dtu",
    "colmap-import": "colmap_import",
    "sfm": "sfm",
    "reconstruct": "reconstruct",
    "tnt": "tnt",
    "eth3d": "eth3d",
    "synth": "synth",
    "train": "train",
    "export": "export",
    "demo": "demo",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mocha", description="MoCha-Stereo and MoCha-MVS: stereo and multi-view stereo, fusion, DTU evaluation.")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(f"mocha_mvs.commands.{module_name}")
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _version() -> str:
    from mocha_mvs import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    """Run ``mocha`` with ``argv`` (default ``sys.argv[1:]``) and return the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except MochaError as e:
        print(f"mocha {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mocha {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
