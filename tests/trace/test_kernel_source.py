"""svdag_opencl.device.resolve_includes: the kernels' local headers, resolved on the host."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from svdag_opencl.device import KernelSourceError, kernel_source, resolve_includes


def write(folder: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        (folder / name).write_text(text, encoding="utf-8")


def code_lines(source: str) -> list[str]:
    """The lines of a resolved source, less the #line markers and blank lines."""
    return [line for line in source.splitlines() if line.strip() and not line.startswith("#line")]


def test_nested_includes_are_inlined_in_place(tmp_path: Path) -> None:
    write(
        tmp_path,
        {
            "main.cl": '#include "a.h"\nkernel main\n',
            "a.h": 'a first\n#include "b.h"  // b holds the rest\na last\n',
            "b.h": "b only",  # (no final newline)
        },
    )
    source = resolve_includes("main.cl", tmp_path)
    assert code_lines(source) == ["a first", "b only", "a last", "kernel main"]
    assert "#include" not in source


def test_each_file_is_included_once(tmp_path: Path) -> None:
    write(
        tmp_path,
        {
            "main.cl": '#include "a.h"\n#include "b.h"\n#include "a.h"\nmain\n',
            "a.h": '#include "common.h"\na\n',
            "b.h": '#include "common.h"\n#include "b.h"\nb\n',  # itself too
            "common.h": "common\n",
        },
    )
    assert code_lines(resolve_includes("main.cl", tmp_path)) == ["common", "a", "b", "main"]


def test_line_markers_name_the_file_and_line(tmp_path: Path) -> None:
    write(tmp_path, {"main.cl": 'one\n#include "a.h"\nthree\n', "a.h": "a\n"})
    assert resolve_includes("main.cl", tmp_path).splitlines() == [
        '#line 1 "main.cl"',
        "one",
        '#line 1 "a.h"',
        "a",
        '#line 3 "main.cl"',
        "three",
    ]


def test_system_includes_are_kept(tmp_path: Path) -> None:
    write(tmp_path, {"main.cl": "#include <math.h>\nmain\n"})
    assert "#include <math.h>" in resolve_includes("main.cl", tmp_path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('#include "missing.h"\n', r'main\.cl:1: #include "missing\.h": no such file'),
        ('\n#include "../main.cl"\n', r'main\.cl:2: #include "\.\./main\.cl": not the name'),
        ('#include ""\n', r"main\.cl:1: #include \"\": not the name"),
    ],
)
def test_a_bad_include_is_a_clear_error(tmp_path: Path, text: str, message: str) -> None:
    write(tmp_path, {"main.cl": text})
    with pytest.raises(KernelSourceError, match=message):
        resolve_includes("main.cl", tmp_path)


def test_a_missing_program_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(KernelSourceError, match=r"no kernel file 'nothing\.cl'"):
        kernel_source("nothing", tmp_path)


@pytest.mark.parametrize("program", ["trace", "voxelize", "nodetable"])
def test_the_package_programs_resolve_to_one_text(program: str) -> None:
    source = kernel_source(program)
    assert not re.search(r'^\s*#\s*include\s*"', source, re.MULTILINE)
    assert "kernel void" in source or "__kernel void" in source
