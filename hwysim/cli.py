"""The `hwysim` command line. Each subcommand lives in hwysim/commands/; heavy imports happen inside them."""
from __future__ import annotations

import argparse
import os
import sys

from hwysim.commands import (
    ablation, bench, calibrate, checks, collect, demo, eval as eval_command, record, simulate, stats, track, train, view,
)
from hwysim.errors import ConfigError


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad argument in one line (no usage dump) and exits 2."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="hwysim", description="Fast vectorised highway traffic simulator and learned "
                                                      "tactical planner (the SwapTransformer pipeline).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    for module in (demo, collect, stats, train, eval_command, calibrate, ablation, record, view, simulate, bench, track):
        module.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from hwysim.track import TrackError  # lazy: hwysim.track loads numba, which `hwysim --help` must not

    try:
        checks.check_args(args)  # every flag, path and size estimate, before the command reads or writes anything
        return int(args.run(args) or 0)
    except (ConfigError, TrackError) as error:
        print(f"hwysim {args.command}: error: {error}", file=sys.stderr)
        return 2
    except MemoryError:
        print(f"hwysim {args.command}: error: out of memory (the estimates of hwysim/limits.py missed this run; "
              f"use fewer environments or shorter episodes)", file=sys.stderr)
        return 1
    except BrokenPipeError:  # the reader of stdout went away (`hwysim stats DIR | head`): stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
        return 141
    except OSError as error:  # disk full, a folder removed under us, ...: the environment, not the input
        where = f": {error.filename}" if error.filename else ""
        print(f"hwysim {args.command}: error: {error.strerror or error.__class__.__name__}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"hwysim {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
