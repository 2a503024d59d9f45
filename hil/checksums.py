"""File checksums, for a recording's and a model's identity in reports and metadata."""

from __future__ import annotations

import hashlib
from pathlib import Path


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_sidecar(path: Path, digest: str) -> None:
    """Raise ValueError when `<path>.sha256` (the `sha256sum` format) exists and names another digest."""
    sidecar = path.with_name(path.name + ".sha256")
    if not sidecar.is_file():
        return
    words = sidecar.read_text().split()
    expected = words[0].lower() if words else ""
    if expected != digest:
        raise ValueError(f"{path}: sha256 {digest} does not match {sidecar} ({expected})")
