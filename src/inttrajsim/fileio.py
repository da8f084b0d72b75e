"""Files the project writes: atomic writes, output folders that one run holds at a time,
temporary files and folders that an interrupted run leaves behind, and the artefact cache
(compiled network, demand, features) keyed by a digest of what they are built from.

A file is written to a temporary name beside its target and renamed into place when complete,
so an interrupted run never leaves a partial file that looks complete. An output folder is
locked (``flock`` on the folder) for the whole run that writes it: a second
run into the same folder is refused, and the run that holds the lock may delete the temporary
files a killed run left there. The locks are released by the kernel when their process dies,
whatever killed it, so no stale lock ever blocks a rerun.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: writing a table needs no pandas import here
    import pandas as pd

from .errors import InputError

#: Suffix of :func:`atomic_write`'s temporary files.
TEMP_SUFFIX = ".tmp"


def user_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it to ``path``.

    The file gets the mode a plain ``open`` would give it (0666 less the umask), not the
    0600 of the temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMP_SUFFIX, dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~user_umask())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write_csv(path: str | Path, table: pd.DataFrame, index: bool = False) -> Path:
    """``table.to_csv`` through :func:`atomic_write` (the notebooks' tables)."""
    return atomic_write(path, lambda tmp: table.to_csv(tmp, index=index))


def check_output_folder(folder: str | Path, option: str = "--out") -> Path:
    """Create ``folder`` (and its parents) and check that files can be written into it, before
    any long work; :class:`InputError` naming the problem otherwise."""
    if not str(folder).strip():
        raise InputError(f"{option} is empty: pass the path of a folder (e.g. {option} results)")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{option} {folder} is a file, not a folder: choose a folder path")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=folder, prefix=".write-test.", delete=True)
        probe.close()
    except OSError as exc:
        raise InputError(f"{option} {folder} cannot be written ({exc.strerror or exc}): choose "
                         f"a writable folder") from None
    return folder


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete the temporary files of :func:`atomic_write` that a killed run left in ``folder``.
    Call it only while holding the folder's lock (:func:`locked_folder`)."""
    stale = [p for p in folder.glob(f".*{TEMP_SUFFIX}") if p.is_file()]
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


@contextmanager
def locked_folder(folder: str | Path, option: str = "--out") -> Iterator[Path]:
    """Hold ``folder`` for one run: checked writable, locked against a second run at the same
    time (refused with :class:`InputError`), cleaned of a killed run's temporary files.

    The lock is ``flock`` on the folder itself, so it leaves no file behind.
    """
    folder = check_output_folder(folder, option)
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES):
                raise
            raise InputError(f"{folder} is being written by another inttrajsim run: wait for "
                             f"it to finish or choose another {option}") from None
        remove_stale_temporaries(folder)
        yield folder
    finally:
        os.close(fd)  # releases the lock


@contextmanager
def locked_build(final: Path) -> Iterator[Path | None]:
    """Build the cache folder ``final`` at most once at a time: yields a fresh temporary folder
    beside it (renamed into place by the caller) or None when ``final`` already exists. Holding
    the lock, it deletes the temporary folders of builds that were killed."""
    final.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(final.parent / f".{final.name}.lock", os.O_RDWR | os.O_CREAT, 0o666 & ~user_umask())
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # another process building the same key: wait for it
        if final.exists():
            yield None
            return
        for stale in final.parent.glob(f".{final.name}.*"):
            if stale.is_dir():
                shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))
        try:
            yield tmp
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    finally:
        os.close(fd)


def cache_dir() -> Path:
    """Root of the artefact cache: ``$INTTRAJSIM_CACHE``, else ``~/.cache/inttrajsim``."""
    root = os.environ.get("INTTRAJSIM_CACHE")
    if root:
        return Path(root)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "inttrajsim"


def digest(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode() if isinstance(part, str) else part)
        h.update(b"\0")
    return h.hexdigest()[:16]


#: Cache roots whose half-built folders this process has already removed.
_swept_caches: set[Path] = set()


def remove_stale_builds(root: Path) -> list[Path]:
    """Delete the temporary folders (``.KEY.XXXX``) that killed builds of any key left in the
    cache ``root``, each only while no process is building that key (its lock is free)."""
    removed = []
    try:
        entries = list(root.iterdir())
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not (name.startswith(".") and "." in name[1:]) or name.endswith(".lock"):
            continue
        key = name[1:].rsplit(".", 1)[0]
        lock = root / f".{key}.lock"
        try:
            if not entry.is_dir() or not lock.exists():
                continue
            fd = os.open(lock, os.O_RDWR)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # being built right now
            os.close(fd)
            continue
        try:
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
        finally:
            os.close(fd)
    return removed


def build_cached(key: str, build) -> Path:
    """The cache folder ``key``, built by ``build(tmpdir)`` into a temporary folder if missing.

    One process builds a key at a time (:func:`locked_build`); a build killed half-way
    leaves only a temporary folder, which the next run that uses the cache deletes (whatever
    key it builds: :func:`remove_stale_builds`, once per process).
    """
    root = cache_dir()
    if root not in _swept_caches:
        _swept_caches.add(root)
        remove_stale_builds(root)
    final = root / key
    if final.exists():
        return final
    with locked_build(final) as tmp:
        if tmp is not None:
            build(tmp)
            os.chmod(tmp, 0o777 & ~user_umask())
            tmp.rename(final)
    return final
