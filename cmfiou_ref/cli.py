"""The `cmfiou-ref` command: sub-commands are discovered from cmfiou_ref/commands/."""

from __future__ import annotations

import argparse
import sys


def _command_modules():
    from . import commands
    from ._discover import import_submodules

    return sorted(import_submodules(commands), key=lambda m: m.NAME)


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(prog="cmfiou-ref", description="CMF-IoU reference implementation (CPU, NumPy/Numba)")
    parser.add_argument("--version", action="version", version=f"cmfiou-ref {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=mod.HELP)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv=None) -> int:
    from ._platform import tune_allocator

    tune_allocator()  # keep freed buffers for reuse (see _platform); changes no result
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        # Bad input (a named ValueError subclass or a missing file): one clear line, exit status 2.
        print(f"cmfiou-ref {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
