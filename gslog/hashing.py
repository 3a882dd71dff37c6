"""sha256 of files, read in blocks: which input a session came from, which session a run was made from."""
from __future__ import annotations

import hashlib
import os

_BLOCK = 8 << 20


def update_with_file(digest, path: str | os.PathLike):
    """Feed a file's bytes into ``digest`` (a hashlib object; several files can share one); returns it."""
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            digest.update(block)
    return digest


def file_sha256(path: str | os.PathLike) -> str:
    """``sha256:<hex>`` of a file's bytes."""
    return "sha256:" + update_with_file(hashlib.sha256(), path).hexdigest()
