"""The ``svdag`` command.

Each group of subcommands lives in the module that owns it; a module exposes
``register(subparsers)``, which adds its subcommands, each with ``func`` set to a
callable taking the parsed arguments and returning the exit status. Server-side
commands need the ``svdag[server]`` extra; without it they say so.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# (module, the subcommands it registers)
COMMAND_MODULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("svdag_service.cli.build", ("build", "reduce")),
    ("svdag_service.cli.convert", ("convert",)),
    ("svdag_service.cli.serve", ("serve", "worker")),
    ("svdag_service.cli.keys", ("keys",)),
    ("svdag.cli_client", ("submit", "get")),
    ("svdag.cli_export", ("export",)),
)


def _missing(module: str, error: ImportError) -> argparse.ArgumentParser:
    def run(_args: argparse.Namespace) -> int:
        print(
            f"svdag: this command needs {module} ({error}); install svdag[server]",
            file=sys.stderr,
        )
        return 2

    parser = argparse.ArgumentParser(add_help=False)
    parser.set_defaults(func=run)
    return parser


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="svdag", description="Sparse voxel DAGs of triangle meshes."
    )
    from svdag._version import __version__

    parser.add_argument("--version", action="version", version=f"svdag {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name, commands in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ImportError as exc:
            fallback = _missing(module_name, exc)
            for name in commands:
                sub.add_parser(name, parents=[fallback], help=f"(needs {module_name})")
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``svdag``; returns the exit status (2 for bad input)."""
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
    except KeyboardInterrupt:
        print("svdag: interrupted", file=sys.stderr)
        return 130
    return int(status or 0)


if __name__ == "__main__":
    sys.exit(main())
