"""Writing files so that a crash never leaves a half-written one, and reading them back safely.

Every checkpoint, artifact and result of the project goes through `atomic_write`: the content
goes to a temporary file in the same folder, is flushed to disk, then renamed over the target,
which the file system does in one step.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import torch


def atomic_write(path: str | Path, content: str | bytes) -> Path:
    """Write ``content`` (text as UTF-8) to ``path`` atomically; parent folders are created."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = content.encode() if isinstance(content, str) else content
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def atomic_torch_save(payload: object, path: str | Path) -> Path:
    """``torch.save`` through `atomic_write`."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    return atomic_write(path, buffer.getvalue())


def read_torch_file(path: str | Path, what: str) -> dict:
    """Load a file written by `atomic_torch_save`, turning any corruption into a clear ValueError.

    Only plain data and tensors are accepted (``weights_only=True``): a notice from elsewhere
    cannot run code when loaded.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many kinds for truncated or foreign files
        raise ValueError(f"{path} is not a readable {what} file (truncated or corrupt?): {type(e).__name__}") from None
    if not isinstance(payload, dict):
        raise ValueError(f"{path} is not a {what} file")
    return payload
