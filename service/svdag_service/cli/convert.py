"""``svdag convert``: rewrite a ``.svdag`` file in another encoding (plain or SSVDAG).

The voxels, the grid, the colours and the header's ``builder`` stay; the statistics are
those of the new file (docs/format.md: the plain layout's size accounting, or the ssvdag
encoding's). Converting a file to the encoding it has writes the file the builder would
have written in that encoding.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from svdag import DAG
from svdag.exceptions import FormatError
from svdag_service.builder.pipeline import ENCODINGS, encode_dag
from svdag_service.cli.build import _check_outputs, _finish, _write, fail


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``convert`` to the ``svdag`` command's subparsers."""
    convert = sub.add_parser(
        "convert",
        help="rewrite a .svdag file in another encoding (plain svdag or ssvdag)",
        description="Read a .svdag file (any encoding; every check) and write the same "
        "voxels, grid and colours in the encoding asked for: svdag, the plain DAG, or "
        "ssvdag, the DAG minimal under the 8 mirrors of the cube (about half the bytes).",
    )
    convert.add_argument("input", type=Path, metavar="IN.svdag")
    convert.add_argument(
        "--encoding", choices=ENCODINGS, required=True, help="the output's encoding"
    )
    convert.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.svdag")
    convert.add_argument("--stats", type=Path, metavar="STATS.json", help="write statistics here")
    convert.set_defaults(func=run_convert)


def run_convert(args: argparse.Namespace) -> int:
    """``svdag convert``: exit status 0, or 2 (unreadable input, unwritable output)."""
    source: Path = args.input
    output: Path = args.output
    if problem := _check_outputs(output, args.stats):
        return fail(problem)
    start = time.perf_counter()
    try:
        dag = DAG.load(source, validate=True)
    except FormatError as exc:
        return fail(f"{source}: {exc}")
    except OSError as exc:
        return fail(f"{source}: {exc.strerror or exc}")
    loaded = time.perf_counter()
    try:
        stats, data = convert(dag, args.encoding)
    except OverflowError as exc:  # beyond the encoding's addresses
        return fail(f"{source}: {exc}")
    _write(output, data)
    done = time.perf_counter()
    stats["timings"] = {"load": loaded - start, "write": done - loaded, "total": done - start}
    return _finish(output, args.stats, stats)


def convert(dag: DAG, encoding: str) -> tuple[dict[str, Any], bytes]:
    """The statistics and the bytes of ``dag``'s file in ``encoding`` (``svdag``/``ssvdag``).

    The header's ``builder`` and its statistics' ``triangles`` are kept; the counts and
    sizes are the new file's (:func:`svdag_service.builder.pipeline.encode_dag`).
    """
    header = dag.header
    written = header.get("stats")
    triangles = written.get("triangles") if isinstance(written, dict) else None
    extra = {"builder": header["builder"]} if "builder" in header else {}
    return encode_dag(
        dag.nodes,
        dag.grid,
        triangles=triangles if isinstance(triangles, int) else None,
        colors=dag.color_stream,
        encoding=encoding,
        extra=extra,
    )
