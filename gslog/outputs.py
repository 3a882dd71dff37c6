"""Safe outputs for every command: never write over an input or another output; write beside, then rename.

``check_outputs(outputs, inputs)`` refuses (InputError, exit 2) an output that is the same file as one
of the command's inputs or of its other outputs, however it is reached: the same path, a symlink
(paths are resolved) or a hard link (same device and inode). An input folder (``record DIR``) counts
with every file in it: an output that is one of the folder's files is refused, a new file in the
folder is not.

``partial_path(path)`` is the temporary name an output is written under, in the same folder (so the
final rename is atomic): ``NAME.<random>.partial``. ``atomic_output(path)`` yields it and renames it
to ``path`` only when the block succeeds; on an error or a Ctrl-C it removes it, so a failed command
leaves the old file as it was and no partial file. MCAP outputs use ``McapWriter``, which follows
the same scheme but finishes and renames the file on Ctrl-C too; a SIGKILLed command leaves its
``.partial`` file, which ``gslog recover`` reads.

An output that exists and is not a regular file (``/dev/null``, ``/dev/full``, a pipe) is written
directly: it cannot be renamed over. A write that fails (a full disk, no permission, ``/proc``) is
one ``InputError`` naming the output and the reason.
"""
from __future__ import annotations

import os
import stat
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from gslog.errors import InputError

PARTIAL_SUFFIX = ".partial"


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _folder_files(folder: Path) -> set[tuple[int, int]]:
    """(device, inode) of every regular file under ``folder``."""
    ids = set()
    for root, _, files in os.walk(folder):
        for name in files:
            ident = _identity(Path(root) / name)
            if ident is not None:
                ids.add(ident)
    return ids


def check_output_path(path: str | os.PathLike) -> None:
    """InputError unless ``path`` can be a new or replaced file: not a folder, in a folder that exists."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, "output is a folder; give a file name")
    if not path.parent.is_dir():
        raise InputError(path, "output folder does not exist")


def check_outputs(outputs: Iterable[str | os.PathLike | None], inputs: Iterable[str | os.PathLike | None]) -> None:
    """Refuse outputs that are folders, lie in no folder, or would overwrite an input or each other
    (see the module docstring).

    ``None`` entries (an option not given) are skipped; inputs that do not exist are ignored.
    """
    outs = [Path(p) for p in outputs if p is not None]
    ins = [Path(p) for p in inputs if p is not None]
    for out in outs:  # before any work is done, not when the output is opened at the end
        check_output_path(out)
    seen: dict[Path, Path] = {}
    for out in outs:
        resolved = out.resolve()
        if resolved in seen:
            raise InputError(out, f"given as two outputs ({seen[resolved]} and {out})")
        seen[resolved] = out
    out_ids = {}
    for out in outs:
        ident = _identity(out)
        if ident is not None:
            if ident in out_ids:
                raise InputError(out, f"is the same file as the other output {out_ids[ident]}")
            out_ids[ident] = out
    for src in ins:
        src_resolved = src.resolve()
        src_id = _identity(src)
        for out in outs:
            resolved = out.resolve()
            if resolved == src_resolved or (src_id is not None and _identity(out) == src_id):
                raise InputError(out, f"output would overwrite the input {src}")
        if src.is_dir():
            existing = [o for o in outs if o.exists()]
            if not existing:
                continue
            inside = [o for o in existing if o.resolve().is_relative_to(src_resolved)]
            if inside:
                raise InputError(inside[0], f"output would overwrite a file of the input folder {src}")
            linked = [o for o in existing if o.stat().st_nlink > 1]
            if linked:
                files = _folder_files(src)
                for o in linked:
                    if _identity(o) in files:
                        raise InputError(o, f"output is a hard link to a file of the input folder {src}")


def writes_in_place(path: str | os.PathLike) -> bool:
    """True for an existing output that is not a regular file (a device, a pipe): written directly."""
    try:
        return not stat.S_ISREG(os.stat(path).st_mode)
    except OSError:
        return False


def partial_path(path: str | os.PathLike) -> Path:
    """A new, empty temporary file beside ``path`` (``NAME.<random>.partial``); InputError if it cannot be made."""
    path = Path(path)
    folder = path.parent
    check_output_path(path)
    try:
        fd, name = tempfile.mkstemp(prefix=path.name + ".", suffix=PARTIAL_SUFFIX, dir=folder)
    except OSError as e:
        raise write_error(path, e) from None
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # the mode open() would give a new file, not mkstemp's 0600
    finally:
        os.close(fd)
    return Path(name)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_error(path: str | os.PathLike, e: OSError) -> InputError:
    """The one-line error for an output that cannot be written."""
    return InputError(path, f"cannot write ({e.strerror or type(e).__name__})")


def commit(partial: Path, path: str | os.PathLike) -> None:
    """Put the finished ``partial`` in place of ``path`` (atomic within a folder)."""
    try:
        os.replace(partial, path)
    except OSError as e:
        partial.unlink(missing_ok=True)
        raise write_error(path, e) from None


@contextmanager
def atomic_output(path: str | os.PathLike) -> Iterator[Path]:
    """Yield the name to write ``path``'s content to; it becomes ``path`` only if the block succeeds."""
    path = Path(path)
    if writes_in_place(path):
        try:
            yield path
        except OSError as e:
            raise write_error(path, e) from None
        return
    partial = partial_path(path)
    try:
        yield partial
    except OSError as e:
        partial.unlink(missing_ok=True)
        raise write_error(path, e) from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    commit(partial, path)
