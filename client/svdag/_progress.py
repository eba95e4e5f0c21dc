"""The client's progress bars (tqdm, on stderr): a build's percent, a download's bytes."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import httpx

if TYPE_CHECKING:
    from tqdm import tqdm


def build_bar(job_id: str) -> tqdm[Any]:
    """A 0-100 % bar of the build job ``job_id``; :func:`show` moves it."""
    from tqdm.auto import tqdm

    bar: tqdm[Any] = tqdm(
        total=100,
        desc=job_id[:12],
        unit="%",
        bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}]",
        file=sys.stderr,
    )
    return bar


def show(bar: tqdm[Any], job: Mapping[str, Any]) -> None:
    """Show a job object (``GET /jobs/{id}``) on its bar: progress, status and stage."""
    value = 100.0 * max(0.0, min(1.0, float(job.get("progress") or 0.0)))
    if job.get("status") == "done":
        value = 100.0
    status, stage = str(job.get("status")), str(job.get("stage") or "")
    where = status if stage in ("", status) else f"{status}: {stage}"
    bar.n = round(value, 1)
    bar.set_description_str(f"{str(job.get('id'))[:12]} {where}", refresh=False)
    bar.refresh()


def download_bar(label: str | None, response: httpx.Response) -> tqdm[Any]:
    """A byte progress bar of a download (a disabled one without a label)."""
    from tqdm.auto import tqdm

    length = response.headers.get("content-length")
    total = int(length) if length and length.isdigit() else None
    bar: tqdm[Any] = tqdm(
        total=total,
        desc=label,
        unit="B",
        unit_scale=True,
        unit_divisor=1024,
        file=sys.stderr,
        disable=label is None,
    )
    return bar
