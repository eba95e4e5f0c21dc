"""A sparse voxel DAG read from a ``.svdag`` file, and the queries it answers.

:class:`DAG` answers point membership, ray casts, dense boxes, voxel counts and voxel
enumeration on the file's payload words as stored (:mod:`svdag._reader`,
:mod:`svdag._words`), vectorized over the queries with numpy. :meth:`DAG.load` of a
path memory-maps the file: the checks linear in the file (crc, masks, tiling, pointer
bounds and targets, leaves) run at load in chunks, and what needs per-node arrays
(check 30's voxel count, version 2's stored counts, minimality; the ``nodes`` arrays
and ``stats``) waits for :meth:`DAG.validate` or the first use (docs/format.md, "which
layer runs what"). ``DAG(bytes)`` checks everything at once, as it always did.

Coordinates: *mesh coordinates* are those of the uploaded mesh; voxel
``(i, j, k)`` is the box ``origin + s * (i, j, k) .. origin + s * (i + 1, j + 1, k + 1)``
with ``s = voxel_size`` (see :class:`Grid`). A point on a face shared by two
voxels belongs to the upper one (boxes are half-open, ``[lo, hi)``).

A version 2 file may hold one 8-bit sRGB colour per set voxel (:attr:`DAG.has_colors`):
:meth:`DAG.colors` reads the colours of voxels and ``DAG.raycast(..., colors=True)``
those of the hit voxels, through the voxels' depth-first indices (the subtree counts
of the file's ``counts`` section) and the compressed stream (:mod:`svdag.colors`).
"""

from __future__ import annotations

import copy
import mmap
import os
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import svdag.format as fmt
from svdag import _words as wq
from svdag import ssvdag
from svdag._reader import MAX_DENSE_RESOLUTION, ColoredHits, DagQueries, Hits
from svdag._scan import scan
from svdag.colors import ColorStream
from svdag.exceptions import FormatError
from svdag.grid import Grid
from svdag.voxel_order import subtree_counts

__all__ = ["DAG", "MAX_DENSE_RESOLUTION", "ColoredHits", "Grid", "Hits"]

PathOrBytes = str | os.PathLike[str] | bytes | bytearray | memoryview
_COPY_SLICE = 1 << 26  # bytes per write when a mapped file is saved


def _layout(file: fmt.SvdagFile) -> wq.Layout:
    return wq.Layout(
        depth=file.depth,
        offsets=tuple(lv.offset for lv in file.levels),
        sizes=tuple(lv.words for lv in file.levels),
    )


def _plain_file(file: fmt.SvdagFile) -> tuple[fmt.SvdagFile, fmt.DagNodes | None]:
    """The file in the plain layout of docs/format.md, which every query reads: ``file``
    itself (its words read in place) and None, or for an SSVDAG file a plain file decoded
    in memory and its nodes.

    An SSVDAG file is decoded (:func:`svdag.ssvdag.to_nodes`: all its checks, minimality
    under mirrors included) into :class:`svdag.nodes.DagNodes` and laid out with
    :func:`svdag.format.to_payload`; its colours' subtree counts are those of the plain
    nodes (the colour stream's depth-first order does not depend on the encoding). The
    returned file keeps the original header; its ``levels`` are the plain layout's.
    """
    if not ssvdag.is_ssvdag(file.header):
        fmt.require_plain(file.header)
        return file, None
    nodes = ssvdag.to_nodes(file)
    words, levels = fmt.to_payload(nodes)
    plain = fmt.SvdagFile(header=file.header, words=words, levels=levels, colors=file.colors)
    if file.counts is not None:
        plain.counts = subtree_counts(nodes)
    file.color_stream()
    return plain, nodes


class _Crc(threading.Thread):
    """Check 17 (the payload's CRC-32) in a thread of its own (zlib releases the GIL)."""

    def __init__(self, payload: memoryview, header: Mapping[str, Any]) -> None:
        super().__init__(name="svdag-crc", daemon=True)
        self._payload, self._header = payload, header
        self.problem: str | None = None

    def run(self) -> None:
        self.problem = fmt.payload_crc_problem(self._payload, self._header)
        self._payload = memoryview(b"")

    def check(self) -> None:
        """Wait for the CRC; FormatError when it does not match."""
        self.join()
        if self.problem is not None:
            raise FormatError(self.problem)


class DAG(DagQueries):
    """A minimal sparse voxel DAG of a ``2^depth`` grid, from a ``.svdag`` file.

    Build one with :meth:`load` (a path, memory-mapped, or the file's bytes) or
    :meth:`from_nodes`; ``DAG(data)`` is ``DAG.load(data)`` for bytes. The file's
    bytes are kept as they are, so :meth:`save` writes them back unchanged.

    Raises:
        FormatError: the bytes are not a valid ``.svdag`` file; the message says why.
    """

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        # bytes are immutable: kept as they are; anything else is copied once.
        raw = data if isinstance(data, bytes) else bytes(memoryview(data).cast("B"))
        file = fmt.decode(raw)
        nodes = fmt.to_nodes(file) if not ssvdag.is_ssvdag(file.header) else None
        if nodes is not None and not fmt.is_minimal(nodes):
            raise FormatError("the DAG is not minimal: one level holds two equal nodes")
        self._open(raw, file, nodes)

    def _open(
        self, data: bytes | memoryview, file: fmt.SvdagFile, nodes: fmt.DagNodes | None
    ) -> None:
        """Set up a checked file: ``nodes`` when checks 30-31 (and 2.13) passed. An SSVDAG
        file is decoded here, with all its checks (:func:`_plain_file`)."""
        plain, decoded = _plain_file(file)
        if decoded is not None:
            nodes = decoded
        self._data = data
        self._file = file
        self._plain = plain
        self._nodes = nodes
        self._validated = nodes is not None
        self._header = file.header
        self._levels = list(file.levels)
        self._grid = Grid.from_header(file.header)
        self._lay = _layout(plain)
        self._src = wq.ArrayWords(plain.words)
        self._starts = scan(self._src, plain.levels, file.depth)
        self._compiled = True
        self._stats: dict[str, Any] | None = None
        self._stream: ColorStream | None = file.color_stream()

    # ------------------------------------------------------------------ construction

    @classmethod
    def load(cls, source: PathOrBytes, *, validate: bool = False) -> DAG:
        """Read and check a ``.svdag`` file.

        A path is memory-mapped: the payload's words are read in place (the pages the
        queries touch stay in the page cache, not in the process's own memory). At
        load run the checks linear in the file (docs/format.md, checks 1-29 and 2.1-2.12,
        2.14-2.15), in chunks; checks 30, 2.13 and 31 run on :meth:`validate` (or with
        ``validate=True``), or when :attr:`nodes` or :attr:`stats` first build the
        nodes. Bytes are checked whole at once (all checks), as ``DAG(bytes)``. An
        SSVDAG file (``"encoding": "ssvdag"``) is decoded whole at load, path or bytes,
        with all its checks, into the plain DAG's nodes and words in memory (about
        35 bytes a plain node and its plain payload).

        Args:
            source: a file path, or the file's bytes.
            validate: for a path, also run checks 30, 2.13 and 31 now.

        Raises:
            FormatError: bad magic, header, crc or node structure (the message says which).
            OSError: the path cannot be read.
        """
        if isinstance(source, bytes | bytearray | memoryview):
            return cls(source)
        dag = cls._mapped(Path(source))
        if validate:
            dag.validate()
        return dag

    @classmethod
    def _mapped(cls, path: Path) -> DAG:
        with path.open("rb") as fh:
            if os.fstat(fh.fileno()).st_size == 0:
                return cls(b"")  # mmap cannot map an empty file: the same FormatError
            view = memoryview(mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ))
        file = fmt.decode_mapped(view)
        crc = _Crc(fmt.payload_view(view, file.header), file.header)
        crc.start()
        dag = cls.__new__(cls)
        try:
            fmt.read_sections(file, view, copy_counts=False)
            dag._open(view, file, None)
        except FormatError:
            crc.check()  # a bad CRC is check 17: it comes first
            raise
        crc.check()
        return dag

    @classmethod
    def from_nodes(
        cls,
        nodes: fmt.DagNodes,
        *,
        origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
        voxel_size: float = 1.0,
        extra: Mapping[str, Any] | None = None,
        colors: bytes | None = None,
    ) -> DAG:
        """A DAG of in-memory nodes (encoded to a file and validated like one that was read).

        Args:
            nodes: a minimal DAG.
            origin: mesh coordinates of the grid's minimum corner.
            voxel_size: voxel edge in mesh units.
            extra: more header keys (see :func:`svdag.format.encode`).
            colors: the SVCC colour stream of its voxels in depth-first order
                (:func:`svdag.colors.encode`): a version 2 file. None: version 1.
        """
        data = fmt.encode(
            nodes,
            voxels=nodes.voxel_count(),
            origin=origin,
            voxel_size=voxel_size,
            extra=extra,
            colors=colors,
        )
        return cls(data)

    def validate(self) -> DAG:
        """Run the checks :meth:`load` of a path leaves for later (once): check 30 (the
        voxels counted through the DAG are the header's), 2.13 (version 2: the stored
        subtree counts are the DAG's) and 31 (minimality).

        It builds the nodes as arrays (:attr:`nodes`), about 35 bytes a node.

        Returns:
            this DAG.

        Raises:
            FormatError: the first check that fails (docs/format.md's message).
        """
        if not self._validated:
            nodes = self._nodes if self._nodes is not None else fmt.to_nodes(self._file)
            if not fmt.is_minimal(nodes):
                raise FormatError("the DAG is not minimal: one level holds two equal nodes")
            self._nodes, self._validated = nodes, True
        return self

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the ``.svdag`` file (the exact bytes it was read from)."""
        target = Path(path)
        tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
        with tmp.open("wb") as out:
            view = memoryview(self._data)
            for a in range(0, len(view), _COPY_SLICE):
                out.write(view[a : a + _COPY_SLICE])
        os.replace(tmp, target)

    def to_bytes(self) -> bytes:
        """The ``.svdag`` file's bytes (a mapped file is read whole into memory)."""
        return self._data if isinstance(self._data, bytes) else bytes(self._data)

    # ------------------------------------------------------------------ properties

    @property
    def nodes(self) -> fmt.DagNodes:
        """The nodes as arrays (:class:`svdag.format.DagNodes`); do not modify them.

        A mapped file builds them on first use (with checks 18-30 and 2.13-2.15 of
        ``format.to_nodes``): about 35 bytes a node.
        """
        if self._nodes is None:
            self._nodes = fmt.to_nodes(self._file)
        return self._nodes

    @property
    def color_stream(self) -> bytes | None:
        """The SVCC colour stream as stored (:mod:`svdag.colors`), or None."""
        return self._file.colors

    @property
    def nbytes(self) -> int:
        """Size of the DAG: ``4 W`` bytes of payload (docs/format.md, size accounting)."""
        return 4 * int(self._file.words.shape[0])

    @property
    def stats(self) -> dict[str, Any]:
        """Statistics of the DAG, the keys the service's builder writes.

        Computed from the nodes (:attr:`nodes`, built on first use for a mapped file):
        ``depth``, ``resolution``, ``voxels``, ``grid``
        (``origin``, ``voxel_size``), ``levels`` (per level, root first: ``level``,
        ``svo_nodes``, ``dag_nodes``), ``svo_nodes`` and ``dag_nodes`` (totals; the SVO is
        the octree the DAG reduces), ``svo_bytes`` and ``dag_bytes`` (docs/format.md
        size accounting), ``reduction`` (``svo_nodes / dag_nodes``) and ``bits_per_voxel``
        (``8 dag_bytes / voxels``). With colours, ``colors``: ``count`` (colours),
        ``bytes`` (the stream's length), ``bits_per_voxel`` (``8 bytes / count``),
        ``max_error`` (the bound every channel keeps, 0: lossless) and ``blocks``. Other
        members of the header's ``"stats"`` object, if the file has one (the builder's
        ``triangles``), are kept. ``encoding`` is ``"svdag"`` or ``"ssvdag"``; an SSVDAG
        file's stats count its stored nodes and add the plain DAG's (:meth:`_encoding_stats`).
        """
        if self._stats is None:
            nodes = self.nodes
            dag_nodes = nodes.level_nodes()
            svo_nodes = nodes.svo_level_nodes()
            svo_total, dag_total = sum(svo_nodes), sum(dag_nodes)
            computed: dict[str, Any] = {
                "depth": self.depth,
                "resolution": self.resolution,
                "voxels": self.voxels,
                "grid": self._grid.to_json(),
                "levels": [
                    {"level": i, "svo_nodes": s, "dag_nodes": d}
                    for i, (s, d) in enumerate(zip(svo_nodes, dag_nodes, strict=True))
                ],
                "svo_nodes": svo_total,
                "dag_nodes": dag_total,
                "svo_bytes": nodes.svo_bytes(),
                "dag_bytes": self.nbytes,
                "reduction": svo_total / dag_total if dag_total else 0.0,
                "bits_per_voxel": 8.0 * self.nbytes / self.voxels if self.voxels else 0.0,
            }
            computed.update(self._encoding_stats(nodes))
            written = self._file.header.get("stats")
            old = written if isinstance(written, dict) else {}
            if self._stream is not None:
                old_colors = old.get("colors")
                computed["colors"] = {
                    **(old_colors if isinstance(old_colors, dict) else {}),
                    **self._color_stats(self._stream),
                }
            self._stats = {**old, **computed}
        return copy.deepcopy(self._stats)

    def _encoding_stats(self, nodes: fmt.DagNodes) -> dict[str, Any]:
        """``encoding``; for an SSVDAG file also the stored (mirror-minimal) node counts
        as ``levels[].dag_nodes`` and ``dag_nodes``, the plain DAG's as ``svdag_nodes``,
        ``svdag_bytes`` (the plain payload's ``4 W``), ``symmetry_ratio``
        (``dag_bytes / svdag_bytes``) and ``reduction`` from the stored nodes
        (docs/format.md, the ssvdag encoding's size accounting)."""
        if not ssvdag.is_ssvdag(self._header):
            return {"encoding": fmt.PLAIN_ENCODING}
        plain_nodes = nodes.level_nodes()
        stored = [lv.nodes for lv in self._levels]
        svo = nodes.svo_level_nodes()
        svdag_bytes = 4 * int(self._plain.words.shape[0])
        return {
            "encoding": ssvdag.ENCODING,
            "levels": [
                {"level": i, "svo_nodes": s, "dag_nodes": d, "svdag_nodes": p}
                for i, (s, d, p) in enumerate(zip(svo, stored, plain_nodes, strict=True))
            ],
            "dag_nodes": sum(stored),
            "svdag_nodes": sum(plain_nodes),
            "svdag_bytes": svdag_bytes,
            "symmetry_ratio": self.nbytes / svdag_bytes if svdag_bytes else 0.0,
            "reduction": sum(svo) / sum(stored) if sum(stored) else 0.0,
        }

    def _color_stats(self, stream: ColorStream) -> dict[str, Any]:
        size = len(self._file.colors or b"")
        return {
            "count": stream.count,
            "bytes": size,
            "bits_per_voxel": 8.0 * size / stream.count if stream.count else 0.0,
            "max_error": stream.max_error,
            "blocks": stream.blocks,
        }

    def __repr__(self) -> str:
        colors = " colors" if self.has_colors else ""
        nodes = sum(lv.nodes for lv in self._levels)
        return (
            f"<DAG depth={self.depth} voxels={self.voxels} "
            f"nodes={nodes} nbytes={self.nbytes}{colors}>"
        )

    # ------------------------------------------------------------------ colours

    def _color_tables(
        self,
    ) -> tuple[list[wq.LevelStarts], list[NDArray[np.unsignedinteger[Any]]]]:
        counts = self._plain.counts
        assert counts is not None  # a file with colours has counts (docs/format.md)
        return self._starts, counts[:-1]
