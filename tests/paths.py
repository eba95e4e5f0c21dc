"""Where the tests find the repository and the shared meshes and octrees.

``../shared`` beside the checkout (what ``.ci/run`` gets); every test module takes
these paths from here.
"""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
"""The checkout's root (the folder of ``pyproject.toml``)."""

SHARED = REPO.parent / "shared"
"""The meshes and octrees shared by the tests and the benchmarks, beside the checkout."""

MESHES = SHARED / "meshes"
OCTREES = SHARED / "octree"
