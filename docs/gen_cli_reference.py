"""Writes reference/cli.md at build time (mkdocs-gen-files): every command's --help from hwysim.cli.build_parser().

The flags are documented once, in the argparse parsers; this page is their output and is never edited by hand.
"""
from __future__ import annotations

import argparse
import os

import mkdocs_gen_files

os.environ["COLUMNS"] = "100"  # argparse wraps help at $COLUMNS: a fixed width gives the same page everywhere

from hwysim.cli import build_parser  # noqa: E402  (after COLUMNS is set)


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """{name: parser} of every subcommand, in the order `hwysim --help` lists them."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def page() -> str:
    parser = build_parser()
    lines = ["# Command line", "",
             "Generated from the argparse parsers (`hwysim.cli.build_parser()`) when the site is built: the same",
             "text as `hwysim COMMAND --help`.", "",
             "```text", parser.format_help().rstrip(), "```", ""]
    for name, sub in subcommands(parser).items():
        lines += [f"## hwysim {name}", "", "```text", sub.format_help().rstrip(), "```", ""]
    return "\n".join(lines)


with mkdocs_gen_files.open("reference/cli.md", "w") as handle:
    handle.write(page())
