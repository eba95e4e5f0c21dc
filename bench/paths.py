"""Where the benchmarks find the repository and the shared meshes: ``../shared`` beside
the checkout, as for the tests (``tests/paths.py``). The scripts run as
``python bench/NAME.py``, so this folder is on their import path."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
"""The checkout's root (the folder of ``pyproject.toml``)."""

MESHES = ROOT.parent / "shared" / "meshes"
"""The meshes shared by the tests and the benchmarks."""
