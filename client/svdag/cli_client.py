"""``svdag submit`` and ``svdag get``: the client side of the ``svdag`` command.

``svdag submit MESH --server URL [-d DEPTH] [-o OUT.svdag]`` uploads a mesh, shows
the build's progress and saves the DAG; ``svdag get ID --server URL [-o OUT]``
downloads a built DAG, both streamed to the file (a DAG is never whole in memory).
Both print one line about the DAG on stdout; errors go to
stderr with exit status 1 (2 for bad arguments).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import svdag.format as fmt
from svdag.client import DEFAULT_BASE_URL, Client
from svdag.exceptions import SvdagError


def _bounds(text: str) -> tuple[float, float, float, float]:
    try:
        x, y, z, side = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"bounds must be 'x,y,z,side' (four numbers), not {text!r}"
        ) from None
    return x, y, z, side


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server",
        metavar="URL",
        default=os.environ.get("SVDAG_SERVER", DEFAULT_BASE_URL),
        help="the service's URL (default: $SVDAG_SERVER or %(default)s)",
    )
    parser.add_argument(
        "--token", default=os.environ.get("SVDAG_TOKEN"), help="bearer token ($SVDAG_TOKEN)"
    )
    parser.add_argument(
        "-q", "--quiet", action="store_true", help="no progress bar, no summary line"
    )


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``submit`` and ``get`` to the ``svdag`` command."""
    submit = subparsers.add_parser(
        "submit",
        help="upload a mesh to a server, wait for its DAG and save it",
        description="Upload MESH, show the build's progress, and save the DAG.",
    )
    submit.add_argument(
        "mesh", metavar="MESH", type=Path, help="the mesh file (obj, ply, stl, ...)"
    )
    _common(submit)
    submit.add_argument("-d", "--depth", type=int, default=10, help="grid 2^DEPTH (default 10)")
    submit.add_argument(
        "--bounds", type=_bounds, metavar="X,Y,Z,SIDE", help="grid cube (default: fitted)"
    )
    submit.add_argument(
        "--colors", action="store_true", help="keep the mesh's colours (a version 2 file)"
    )
    submit.add_argument(
        "--color-error",
        type=int,
        default=0,
        metavar="E",
        help="with --colors: per-channel error bound of the stored colours, 0..255 (default 0)",
    )
    submit.add_argument(
        "--encoding",
        choices=("svdag", "ssvdag"),
        default="svdag",
        help="svdag: the plain DAG (default); ssvdag: minimal under mirrors, about half the bytes",
    )
    submit.add_argument(
        "-o", "--output", metavar="OUT.svdag", type=Path, help="where to save (default: MESH.svdag)"
    )
    submit.add_argument(
        "--timeout",
        type=float,
        default=None,
        help="seconds to wait for the build (default: no limit)",
    )
    submit.add_argument(
        "--no-wait", action="store_true", help="print the job id and exit without waiting"
    )
    submit.set_defaults(func=run_submit)

    get = subparsers.add_parser(
        "get",
        help="download a built DAG from a server",
        description="Download the DAG ID and save it.",
    )
    get.add_argument("id", metavar="ID", help="the build id (from submit)")
    _common(get)
    get.add_argument(
        "-o", "--output", metavar="OUT", type=Path, help="where to save (default: ID.svdag)"
    )
    get.set_defaults(func=run_get)


def _client(args: argparse.Namespace) -> Client:
    return Client(args.server, token=args.token)


def _summary(path: Path, dag_id: str | None) -> str:
    with open(path, "rb") as f:
        preamble = f.read(16)
        length = int.from_bytes(preamble[8:16], "little") if len(preamble) == 16 else 0
        header, _ = fmt.read_header(preamble + f.read(length))
    depth = int(header["depth"])
    parts = [f"{path}:"]
    if dag_id:
        parts.append(f"id {dag_id}")
    parts.append(
        f"depth {depth} ({1 << depth}^3), {header['voxels']} voxels, "
        f"{sum(int(level['nodes']) for level in header['levels'])} nodes, "
        f"{4 * int(header['payload_words'])} bytes"
    )
    return " ".join(parts)


def _fail(error: BaseException) -> int:
    print(f"svdag: {error}", file=sys.stderr)
    return 1


def run_submit(args: argparse.Namespace) -> int:
    """``svdag submit``; returns the exit status."""
    mesh: Path = args.mesh
    if not mesh.is_file():
        return _fail(FileNotFoundError(f"no mesh file {str(mesh)!r}"))
    try:
        with _client(args) as client:
            job = client.build(
                mesh,
                args.depth,
                args.bounds,
                wait=False,
                colors=args.colors,
                color_error=args.color_error,
                encoding=args.encoding,
            )
            if args.no_wait:
                print(job.id)
                return 0
            out: Path = args.output or Path(mesh.stem + ".svdag")
            job.download(out, timeout=args.timeout, progress=not args.quiet)
    except (SvdagError, OSError) as exc:
        return _fail(exc)
    return _report(out, job.id, args)


def run_get(args: argparse.Namespace) -> int:
    """``svdag get``; returns the exit status."""
    out: Path = args.output or Path(f"{args.id}.svdag")
    try:
        with _client(args) as client:
            client.download(args.id, out, progress=not args.quiet)
    except (SvdagError, OSError) as exc:
        return _fail(exc)
    return _report(out, args.id, args)


def _report(out: Path, dag_id: str, args: Any) -> int:
    """Print the summary of a saved file (from its header: the file is not loaded)."""
    if not args.quiet:
        try:
            print(_summary(out, dag_id))
        except (SvdagError, OSError) as exc:
            return _fail(exc)
    return 0
