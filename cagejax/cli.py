"""The `cagejax` command line."""

from __future__ import annotations

import argparse
import importlib
import sys

# Modules that add subcommands: each defines `register(subparsers)`, whose parsers set
# `func=callable(args) -> int`.
_SUBCOMMAND_MODULES = ["cagejax._cli_core", "cagejax._cli_cage", "cagejax._cli_augment", "cagejax._cli_animate"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cagejax", description="Cage-based deformation of 3D geometry (JAX)."
    )
    parser.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    try:
        return int(args.func(args) or 0)
    except (OSError, ValueError, KeyError, TypeError, FloatingPointError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"cagejax {args.command}: error: {message}", file=sys.stderr)
        return 1
