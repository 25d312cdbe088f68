"""The `cagejax` command line."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import sys
from pathlib import Path

# Modules that add subcommands: each defines `register(subparsers)`, whose parsers set
# `func=callable(args) -> int`.
_SUBCOMMAND_MODULES = ["cagejax.cli._core", "cagejax.cli._cage", "cagejax.cli._augment", "cagejax.cli._view",
                       "cagejax.cli._animate"]

FLOAT32_HELP = "compute in float32 (default float64); accepted before or after the subcommand"
NO_CACHE_HELP = (
    "do not use the persistent JAX compilation cache ($CAGEJAX_COMPILE_CACHE=0 does the same; "
    "by default it lives in $XDG_CACHE_HOME/cagejax or ~/.cache/cagejax)"
)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("cagejax")
    except PackageNotFoundError:  # running from a source tree
        return "0.0.0"


def compile_cache_dir(disabled: bool = False) -> Path | None:
    """The folder of the command line's persistent compilation cache, or `None` when it is off
    (`--no-compile-cache`, or `CAGEJAX_COMPILE_CACHE` set to `0`/`off`/`false`/`no`). The
    variable may also name the folder; otherwise `$XDG_CACHE_HOME/cagejax` or `~/.cache/cagejax`."""
    setting = os.environ.get("CAGEJAX_COMPILE_CACHE", "").strip()
    if disabled or setting.lower() in ("0", "off", "false", "no"):
        return None
    if setting and setting.lower() not in ("1", "on", "true", "yes"):
        return Path(setting).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cagejax" / "jax"


def _configure_jax(args, *, command: bool) -> None:
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    folder = compile_cache_dir(args.no_compile_cache)
    if folder is None or not command:  # `main([...])` called from Python leaves the cache alone
        return
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # no writable cache folder: run without the cache
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cagejax", description="Cage-based deformation of 3D geometry (JAX)."
    )
    parser.add_argument("--version", action="version", version=f"cagejax {_version()}")
    parser.add_argument("--float32", action="store_true", help=FLOAT32_HELP)
    parser.add_argument("--no-compile-cache", action="store_true", help=NO_CACHE_HELP)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for p in sub.choices.values():  # the global flags after the subcommand too
        for flag, help_text in (("--float32", FLOAT32_HELP), ("--no-compile-cache", NO_CACHE_HELP)):
            if flag not in p._option_string_actions:
                p.add_argument(flag, action="store_true", default=argparse.SUPPRESS, help=help_text)
    return parser


def _one_line(err: BaseException) -> str:
    text = err.args[0] if isinstance(err, KeyError) and err.args else str(err)
    return " ".join(str(text).split()) or type(err).__name__


def _runtime_message(err: BaseException) -> str:
    """The message of a check that failed inside compiled code (an `eqx.error_if` in a solve)."""
    text = str(err)
    found = re.search(r"EquinoxRuntimeError: (.+)", text) or re.search(r"EqxRuntimeError: (.+)", text)
    if found:
        return found.group(1).strip()[:400]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    return (lines[0] if lines else type(err).__name__)[:400]


def main(argv: list[str] | None = None) -> int:
    """Run the command line on `argv` (default `sys.argv[1:]`); returns the exit code. The
    persistent compilation cache is used when run as a command (`argv=None`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from .._interrupt import latching_sigint

    try:
        with latching_sigint():  # an interrupt swallowed by library code still stops the save
            return _run(args, command=argv is None)
    except KeyboardInterrupt:  # also while JAX is imported, before the work starts
        print(f"cagejax {args.command}: interrupted", file=sys.stderr)
        if argv is None:  # a command: leave now, not through a shutdown racing JAX's running threads
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(130)
        return 130


def _run(args, *, command: bool) -> int:
    from jax.errors import JaxRuntimeError

    from .._errors import CagejaxError

    # a check failing inside a host callback is reported below in one line: not also logged
    logging.getLogger("jax._src.callback").setLevel(logging.CRITICAL)
    try:
        _configure_jax(args, command=command)
        return int(args.func(args) or 0)
    except (CagejaxError, OSError) as err:
        print(f"cagejax {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 1
    except JaxRuntimeError as err:  # a check inside a compiled solve (e.g. no convergence)
        print(f"cagejax {args.command}: error: {_runtime_message(err)}", file=sys.stderr)
        return 1
