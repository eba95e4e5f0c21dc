"""Debian packages the test set-up installs when they are missing (Redis, Chromium, OpenVDB).

One installer for every fixture, serialized by a lock file: the suite may run in several
processes (``pytest -n``), and two ``apt-get`` runs at once would fail on dpkg's lock.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

_LOCK = Path(tempfile.gettempdir()) / "svdag-tests-apt.lock"
_APT = ["apt-get", "-o", "DPkg::Lock::Timeout=600", "-q"]
_ENV = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}


def apt_install(*packages: str, recommends: bool = False) -> str | None:
    """Install ``packages`` with apt-get (the package lists refreshed once if that fails;
    with ``recommends``, their recommended packages too); ``None`` once done, else why
    not (not root, no apt-get, apt-get's error)."""
    if shutil.which("apt-get") is None:
        return f"{', '.join(packages)}: there is no apt-get to install them"
    if os.geteuid() != 0:
        return f"{', '.join(packages)}: installing them needs root"
    install = [*_APT, "install", "-y", *([] if recommends else ["--no-install-recommends"])]
    install += packages
    with _LOCK.open("a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = subprocess.run(install, env=_ENV, capture_output=True, text=True, timeout=1200)
        if done.returncode != 0:  # stale package lists: refresh them once
            subprocess.run([*_APT, "update"], env=_ENV, capture_output=True, timeout=1200)
            done = subprocess.run(install, env=_ENV, capture_output=True, text=True, timeout=1200)
    if done.returncode != 0:
        return f"{' '.join(install)} failed: {done.stderr.strip()[-400:]}"
    return None
