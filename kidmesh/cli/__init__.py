"""The `kidmesh` console script: one subcommand per pipeline stage.

Each subcommand lives in its own module `kidmesh.cli.<name>` (hyphens as underscores) exposing
    register(subparsers) -> argparse.ArgumentParser   (cheap: no heavy imports)
    run(args: argparse.Namespace) -> int               (does the work; returns the exit code)
Errors derived from `foundation.errors.KidMeshError` become one line on stderr and their exit
code; anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from foundation.errors import KidMeshError

# Order is the order of the pipeline; it is also the order of `kidmesh --help`.
SUBCOMMANDS = ("phantom", "synth", "preprocess", "reconstruct", "evaluate", "train", "train-locator", "validate",
               "pyeloplasty", "mesh", "solve", "uncertainty", "report")


def _available_modules():
    for name in SUBCOMMANDS:
        try:
            yield name, importlib.import_module(f"kidmesh.cli.{name.replace('-', '_')}")
        except ModuleNotFoundError as err:
            if err.name != f"kidmesh.cli.{name.replace('-', '_')}":
                raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kidmesh",
        description="MRU image -> KidMesh surface -> tagged tetrahedral mesh -> urodynamics.")
    parser.add_argument("--version", action="version", version=f"kidmesh {__import__('kidmesh').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in _available_modules():
        sub_parser = module.register(sub)
        sub_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_run", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args._run(args) or 0)
    except KidMeshError as err:
        print(f"kidmesh {args.command}: error: {err}", file=sys.stderr)
        return err.exit_code
    except KeyboardInterrupt:
        print(f"kidmesh {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
