"""``svdag export IN.svdag --to vdb|hashdag|binvox -o OUT``: a DAG as another program's file
(``--to vdb --level-set``: an OpenVDB level set of its voxels' surface).

Writes OUT whole or not at all (``docs/export.md`` describes each format). ``hashdag``
writes ``*.basic_dag.dag.bin`` and, for a DAG with colours, the
``*.basic_dag.uncompressed_colors.bin`` beside it. Prints one line per file written on
stdout; errors go to stderr: exit status 2 for an input that is not a readable
``.svdag`` file (or bad arguments), 1 for an export that cannot be made (a grid too
large for binvox, a missing program).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from svdag.dag import DAG
from svdag.exceptions import SvdagError
from svdag.export import ExportError, export_binvox, export_hashdag, export_hashdag_colors
from svdag.export.vdb import HALF_WIDTH, export_vdb

TARGETS = ("vdb", "hashdag", "binvox")
HASHDAG_DAG = ".basic_dag.dag.bin"
HASHDAG_COLORS = ".basic_dag.uncompressed_colors.bin"
_SUFFIX = {"vdb": ".vdb", "hashdag": HASHDAG_DAG, "binvox": ".binvox"}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``export`` to the ``svdag`` command."""
    parser = subparsers.add_parser(
        "export",
        help="write a DAG as an OpenVDB, HashDAG or binvox file",
        description="Export IN.svdag to another program's format (docs/export.md).",
    )
    parser.add_argument("input", metavar="IN.svdag", type=Path, help="the DAG file")
    parser.add_argument("--to", required=True, choices=TARGETS, help="the format")
    parser.add_argument(
        "-o",
        "--output",
        metavar="OUT",
        type=Path,
        help="the file to write (default: IN with the format's suffix; for hashdag, a name "
        f"not ending in {HASHDAG_DAG} gets it appended)",
    )
    parser.add_argument(
        "--level-set",
        action="store_true",
        help="with --to vdb: a FloatGrid narrow band level set of the voxels' surface (grid "
        "'surface') instead of the BoolGrid",
    )
    parser.add_argument(
        "--half-width",
        type=float,
        default=HALF_WIDTH,
        metavar="VOXELS",
        help="with --level-set: the band, voxels each side of the surface "
        f"(default {HALF_WIDTH:g})",
    )
    parser.add_argument("-q", "--quiet", action="store_true", help="no summary line")
    parser.set_defaults(func=run_export)


def hashdag_paths(out: Path) -> tuple[Path, Path]:
    """The HashDAG files of ``-o OUT``: the DAG file and its colours file beside it."""
    name = out.name if out.name.endswith(HASHDAG_DAG) else out.name + HASHDAG_DAG
    stem = name.removesuffix(HASHDAG_DAG)
    return out.with_name(name), out.with_name(stem + HASHDAG_COLORS)


def _output(args: argparse.Namespace) -> Path:
    if args.output is not None:
        out: Path = args.output
        return hashdag_paths(out)[0] if args.to == "hashdag" else out
    source: Path = args.input
    return source.with_name(source.name.removesuffix(".svdag") + _SUFFIX[args.to])


def _write(dag: DAG, args: argparse.Namespace, out: Path) -> list[Path]:
    """Export; the files written."""
    target = args.to
    if target == "vdb":
        export_vdb(dag, out, level_set=args.level_set, half_width=args.half_width)
    elif target == "binvox":
        export_binvox(dag, out)
    else:
        dag_file, colors_file = hashdag_paths(out)
        export_hashdag(dag, dag_file)
        if dag.has_colors:
            export_hashdag_colors(dag, colors_file)
            return [dag_file, colors_file]
        return [dag_file]
    return [out]


def run_export(args: argparse.Namespace) -> int:
    """``svdag export``; returns the exit status."""
    try:
        dag = DAG.load(args.input)
    except (SvdagError, OSError) as exc:
        print(f"svdag: {args.input}: {exc}", file=sys.stderr)
        return 2
    if (args.level_set or args.half_width != HALF_WIDTH) and args.to != "vdb":
        print("svdag: --level-set and --half-width need --to vdb", file=sys.stderr)
        return 2
    if not args.half_width > 0:
        print(f"svdag: --half-width must be positive, not {args.half_width:g}", file=sys.stderr)
        return 2
    out = _output(args)
    start = time.perf_counter()
    try:
        written = _write(dag, args, out)
    except (ExportError, OSError) as exc:
        print(f"svdag: {exc}", file=sys.stderr)
        return 1
    seconds = time.perf_counter() - start
    if not args.quiet:
        for path in written:
            print(f"{path}: {args.to}, {path.stat().st_size} bytes, {seconds:.2f} s")
    return 0
