"""Writing files so that a crash never leaves a half-written one, and reading them back safely.

Every checkpoint, artifact and result of the project goes through `atomic_write`: the content
goes to a temporary file in the same folder, is flushed to disk, then renamed over the target,
which the file system does in one step. A process killed mid-write leaves the old file intact and
a temporary ``.<name>.<random>.tmp`` beside it, which `remove_stale_temp_files` clears.

Torch files (notices, bases, agents, checkpoints) carry a SHA-256 checksum of their contents,
checked on load: torch's zip reader does not check its own CRCs, so flipped bytes in a tensor
would otherwise load silently. Their floating-point tensors must also be finite.

TOML files (configs, experiments, arms, robot changes) are read by `read_toml`, whose errors name
the file and what it was meant to be.

Folders that one process writes at a time (run folders, reproduction jobs) are held with
`folder_lock`.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import io
import os
import platform
import tempfile
import tomllib
import warnings
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import torch

fcntl: ModuleType | None
try:
    import fcntl as _fcntl  # folder locks; absent on Windows, where folders are written unlocked

    fcntl = _fcntl
except ImportError:  # pragma: no cover
    fcntl = None

CHECKSUM_KEY = "checksum"
"""The key of a torch file's payload that holds ``"sha256:<hex digest of the rest>"``."""
TEMP_SUFFIX = ".tmp"


def atomic_write(path: str | Path, content: str | bytes) -> Path:
    """Write ``content`` (text as UTF-8) to ``path`` atomically; parent folders are created.

    A failed write (a full disk, a read-only folder) raises `OSError` naming ``path`` and leaves
    whatever ``path`` held before untouched.
    """
    path = Path(path)
    data = content.encode() if isinstance(content, str) else content
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMP_SUFFIX)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except OSError as e:
        # The error of a write through a descriptor names no file: name the one we were writing.
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path


def remove_stale_temp_files(folder: str | Path) -> list[Path]:
    """Delete the temporary files that writers killed mid-write left in ``folder``; return them.

    Only call this while no other process writes the folder (hold its `folder_lock`).
    """
    folder = Path(folder)
    stale = [p for p in folder.glob(f".*{TEMP_SUFFIX}") if p.is_file()] if folder.is_dir() else []
    for path in stale:
        path.unlink()
    return stale


# ---------------------------------------------------------------------- torch files
def atomic_torch_save(payload: dict[str, Any], path: str | Path) -> Path:
    """``torch.save`` of ``payload`` and its checksum, through `atomic_write`."""
    if not isinstance(payload, dict) or CHECKSUM_KEY in payload:
        raise TypeError(f"a torch file's payload is a dict without a {CHECKSUM_KEY!r} key")
    buffer = io.BytesIO()
    torch.save({**payload, CHECKSUM_KEY: content_checksum(payload)}, buffer)
    return atomic_write(path, buffer.getvalue())


def read_torch_file(path: str | Path, what: str, file_format: str | None = None) -> dict[str, Any]:
    """Load a file written by `atomic_torch_save`, turning any damage into a clear ValueError.

    Only plain data and tensors are accepted (``weights_only=True``): a notice from elsewhere
    cannot run code when loaded. With ``file_format``, the payload's ``format`` must be it. The
    checksum is verified (and removed from the returned payload); a file written before checksums
    existed loads with a warning. Every floating-point tensor must be finite: a notice with NaN
    weights is refused here, not at its first step.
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
    if file_format is not None and payload.get("format") != file_format:
        raise ValueError(f"{path} is not a {what} file (format {payload.get('format')!r}, expected {file_format})")
    stored = payload.pop(CHECKSUM_KEY, None)
    if stored is None:
        warnings.warn(
            f"{path} ({what} file, format {payload.get('format')!r}) has no checksum: it was written before "
            "unn checked its files, so damage to it cannot be detected; save it again to add one",
            stacklevel=2,
        )
    else:
        try:
            actual = content_checksum(payload)
        except TypeError:
            actual = None
        if stored != actual:
            raise ValueError(f"{path} is a damaged {what} file: its contents do not match its checksum")
    broken = first_non_finite(payload)
    if broken is not None:
        raise ValueError(f"{path} is a broken {what} file: {broken} holds NaN or infinite values")
    return payload


def content_checksum(payload: Any) -> str:
    """``"sha256:<hex>"`` of a payload of dicts, lists, tuples, scalars, strings and tensors.

    The digest covers every key and value in order, each tensor's dtype, shape and bytes, so it
    is the same before `torch.save` and after `torch.load`.
    """
    digest = hashlib.sha256()
    _feed(digest, payload)
    return f"sha256:{digest.hexdigest()}"


def _feed(digest: Any, value: Any) -> None:
    """Add one value to ``digest``, tagged with its type so that e.g. ``1`` and ``"1"`` differ."""
    if isinstance(value, torch.Tensor):
        tensor = value.detach().cpu().contiguous()
        digest.update(f"T{tensor.dtype}{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        digest.update(f"D{len(value)}|".encode())
        for key, item in value.items():
            _feed(digest, key)
            _feed(digest, item)
    elif isinstance(value, list | tuple):
        digest.update(f"{'L' if isinstance(value, list) else 'U'}{len(value)}|".encode())
        for item in value:
            _feed(digest, item)
    elif isinstance(value, str):
        data = value.encode()
        digest.update(f"S{len(data)}|".encode() + data)
    elif value is None or isinstance(value, bool | int | torch.dtype):
        digest.update(f"{type(value).__name__}:{value}|".encode())
    elif isinstance(value, float):
        digest.update(f"F{value.hex()}|".encode())  # exact, and defined for NaN and inf
    else:
        raise TypeError(f"cannot checksum a {type(value).__name__} in a torch file")


def first_non_finite(payload: Any, where: str = "") -> str | None:
    """The path (``state.net.0.weight``) of the first floating tensor with a NaN or inf, or None."""
    if isinstance(payload, torch.Tensor):
        if payload.is_floating_point() and not bool(torch.isfinite(payload).all()):
            return where or "the file"
        return None
    items: Iterable[tuple[Any, Any]]
    if isinstance(payload, dict):
        items = payload.items()
    elif isinstance(payload, list | tuple):
        items = enumerate(payload)
    else:
        return None
    for key, item in items:
        found = first_non_finite(item, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


# ---------------------------------------------------------------------- folders
class FolderBusy(RuntimeError):
    """Another process holds the lock of a folder right now."""


@contextlib.contextmanager
def folder_lock(
    folder: str | Path, busy: Callable[[str], Exception] | None = None, wait: bool = False
) -> Iterator[bool]:
    """Hold an exclusive lock on ``folder`` (created if missing) while the block runs.

    The lock is an advisory ``flock`` on ``folder/.lock``: the operating system drops it when its
    holder exits, however it exits (even killed), so there is no stale lock to clean up. When
    another process holds it, ``busy(holder)`` is raised (default: `FolderBusy`), ``holder``
    being what that process wrote in the lock file (``pid N on HOST``); with ``wait``, the lock
    is waited for instead. Without ``flock`` (on Windows, and on file systems that refuse it:
    some network mounts; NFS may also grant it per node only) the block runs unlocked, with a
    warning; the context value says whether it is locked.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / ".lock", "a+") as handle:
        locked = _try_lock(handle, folder, busy, wait)
        if locked:
            handle.seek(0)
            handle.truncate()
            handle.write(f"pid {os.getpid()} on {platform.node()}\n")
            handle.flush()
        try:
            yield locked
        finally:
            if locked and fcntl is not None:  # locked implies fcntl
                fcntl.flock(handle, fcntl.LOCK_UN)


def _try_lock(handle: Any, folder: Path, busy: Callable[[str], Exception] | None, wait: bool = False) -> bool:
    """Take the lock (True), find no locking here (False), or raise ``busy(holder)``."""
    if fcntl is None:
        return False
    try:
        fcntl.flock(handle, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "unknown"
        if busy is not None:
            raise busy(holder) from None
        raise FolderBusy(f"{folder} is in use by another process ({holder})") from None
    except OSError as error:
        if error.errno in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            warnings.warn(f"{folder}: this file system refuses flock ({error}); it is written unlocked", stacklevel=4)
            return False
        raise
    return True


def check_writable_folder(folder: str | Path, what: str) -> None:
    """Refuse (ValueError) a folder that exists as a file, lies below a file, or cannot be written.

    Nothing is created: the nearest existing ancestor is what must be a writable folder.
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{what} {folder} is a file, not a folder")
    existing = folder
    while not existing.exists():
        if existing.parent == existing:
            break
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{what} {folder} cannot be created: {existing} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {folder} cannot be written: no write permission in {existing}")


def check_writable_file(path: str | Path, what: str) -> None:
    """Refuse (ValueError) an output file path that is a folder or whose folder cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path} is a folder, not a file")
    try:
        check_writable_folder(path.parent, "folder")
    except ValueError as e:
        raise ValueError(f"{what} {path} cannot be written: {e}") from None


def read_toml(path: str | Path, what: str = "config") -> dict[str, Any]:
    """The table of a TOML file; a missing, folder, binary or malformed file is a ValueError naming
    the file as a ``what`` file (``"config"``, ``"arm"``, ...)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} file {path} is a folder, not a TOML file")
    try:
        return tomllib.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError:
        raise ValueError(f"{what} file {path} does not exist") from None
    except OSError as e:
        raise ValueError(f"{what} file {path} cannot be read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} file {path} is not a TOML file: it is not UTF-8 text (a binary file?)") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{what} file {path} is not valid TOML: {e}") from None
