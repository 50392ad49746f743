"""Atomic result files and result folders.

Each file is written to a temporary file in its folder, then renamed. A command's
result folder is atomic as a set too (:class:`ResultFolder`): the files are written
into a temporary folder beside the target, which then replaces the target in one
rename, so a folder always holds one run (the old one or the new one, never a mix,
no stale files of an earlier run). A lock file beside the folder (``.<name>.lock``,
holding the owner's pid) refuses a second process writing the same folder.
"""
from __future__ import annotations

import csv
import ctypes
import errno
import io
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from .errors import ConfigError


def _umask() -> int:
    """The process umask (reading it means setting it; set it straight back)."""
    m = os.umask(0o022)
    os.umask(m)
    return m


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600; a result file gets the permissions the umask gives any new file
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        v = float(o)
        return v if math.isfinite(v) else None
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if hasattr(o, "__dataclass_fields__"):
        from dataclasses import asdict
        return _jsonable(asdict(o))
    return o


def write_json(path, obj) -> Path:
    """Atomically write ``obj`` as indented JSON (numpy values converted, NaN -> null)."""
    return atomic_write_text(path, json.dumps(_jsonable(obj), indent=2) + "\n")


def write_csv(path, columns: dict) -> Path:
    """Atomically write equal-length columns as CSV with a header row."""
    names = list(columns)
    n = len(next(iter(columns.values()))) if names else 0
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for i in range(n):
        row = []
        for k in names:
            v = columns[k][i]
            if isinstance(v, (int, np.integer)):
                row.append(int(v))
            elif isinstance(v, (float, np.floating)):
                row.append(repr(float(v)))
            else:
                row.append(v)
        w.writerow(row)
    return atomic_write_text(path, buf.getvalue())


def read_csv(path) -> dict:
    """Read a CSV written by :func:`write_csv` into float arrays (strings kept where not numeric)."""
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    out = {}
    for j, k in enumerate(head):
        vals = [r[j] for r in body]
        try:
            out[k] = np.array([float(v) for v in vals])
        except ValueError:
            out[k] = np.array(vals, dtype=object)
    return out


def save_figure(fig, path, crop: bool = True) -> Path:
    """Render a matplotlib figure to PNG and write it atomically.

    ``crop``: cut the image to the drawn artists (``bbox_inches="tight"``), which lays the
    figure out once more before it is drawn; False for figures already laid out to their size
    (``tight_layout``).
    """
    return atomic_write_bytes(path, figure_png(fig, crop))


#: zlib level of the PNGs: 1 instead of PIL's 6 encodes the main job's response figure in a third of
#: the time (0.10 -> 0.03 s of its 0.38 s) for 8 % more bytes
PNG_COMPRESS_LEVEL = 1


def figure_png(fig, crop: bool = True) -> bytes:
    """A matplotlib figure rendered to PNG bytes (120 dpi; ``crop`` as in :func:`save_figure`)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight" if crop else None,
                pil_kwargs={"compress_level": PNG_COMPRESS_LEVEL})
    return buf.getvalue()


# ------------------------------------------------------------------ result folders
#: name of the marker file that says "this folder is a wm-casadi result folder"
MARKER = ".wm-casadi.json"
#: suffixes of the files a wm-casadi command writes (a folder holding only these may be replaced)
RESULT_SUFFIXES = (".csv", ".json", ".jsonl", ".png", ".parquet", ".txt")
#: characters the temporary folder and the lock file add to the folder's name
_NAME_EXTRA = len(".") + len(".12345678.tmp") + 8


def _nearest_existing(p: Path) -> Path:
    while not os.path.lexists(p):
        if p.parent == p:
            break
        p = p.parent
    return p


def check_output_folder(path, what: str = "--out") -> Path:
    """Check that a result folder can be created (or replaced) at ``path``; nothing is written.

    Raises
    ------
    ConfigError
        Naming ``what`` and the reason: an existing file, a path under a file, a folder
        that is not writable, a name too long, a folder that holds other files than
        results, or the working directory (or one of its parents).
    """
    if path is None or str(path).strip() == "":
        raise ConfigError(f"{what}: empty path")
    p = Path(os.path.abspath(os.fspath(path)))
    if p.parent == p:
        raise ConfigError(f"{what} {path}: the file-system root cannot be a result folder")
    anchor = _nearest_existing(p.parent)
    if not anchor.is_dir():
        raise ConfigError(f"{what} {path}: {anchor} is a file, not a folder")
    try:
        name_max = os.pathconf(anchor, "PC_NAME_MAX")
        path_max = os.pathconf(anchor, "PC_PATH_MAX")
    except (OSError, ValueError):  # pragma: no cover - pathconf unsupported
        name_max, path_max = 255, 4096
    for part in p.relative_to(anchor).parts[:-1]:
        if len(os.fsencode(part)) > name_max:
            raise ConfigError(f"{what} {path}: folder name {part[:20]}... longer than {name_max} bytes")
    if len(os.fsencode(p.name)) > name_max - _NAME_EXTRA:
        raise ConfigError(f"{what} {path}: name longer than {name_max - _NAME_EXTRA} bytes (the file system "
                          f"allows {name_max}; the temporary folder beside it needs {_NAME_EXTRA} more)")
    if len(os.fsencode(str(p))) + _NAME_EXTRA > path_max:
        raise ConfigError(f"{what} {path}: path longer than {path_max - _NAME_EXTRA} bytes")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {path}: folder {anchor} is not writable")
    if os.path.lexists(p):
        if p.is_symlink() or not p.is_dir():
            raise ConfigError(f"{what} {path}: exists and is not a folder")
        cwd = Path(os.getcwd())
        if p == cwd or p in cwd.parents:
            raise ConfigError(f"{what} {path}: is the working directory or one of its parents; "
                              "choose a folder of its own")
        entries = list(os.scandir(p))
        if entries and not os.path.exists(p / MARKER):
            other = [e.name for e in entries if e.is_dir(follow_symlinks=False)
                     or not e.name.endswith(RESULT_SUFFIXES)]
            if other:
                raise ConfigError(f"{what} {path}: folder holds files that are not wm-casadi results "
                                  f"(e.g. {other[0]!r}) and would be replaced; choose a new or empty folder")
    return p


def _proc_start(pid: int) -> str | None:
    """Start time of process ``pid`` (field 22 of /proc/<pid>/stat), or None where unavailable."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            data = fh.read()
        return data[data.rfind(b")") + 2:].split()[19].decode()
    except (OSError, IndexError):
        return None


def process_alive(pid: int, start: str | None = None) -> bool:
    """Whether process ``pid`` exists (a zombie included); with ``start`` (its start time as
    :func:`_proc_start` gives it), whether it is still that process (pid reuse detected)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    now = _proc_start(pid)
    return start is None or now is None or now == start


#: the lock files' descriptors this process holds (a forked child closes its copies)
_HELD_LOCKS: set = set()


def _close_held_locks_in_child() -> None:
    # a forked process (the run's worker) must not keep a folder's lock alive after its owner
    # has released it or died: the flock belongs to the open file, which the copy shares
    for fd in list(_HELD_LOCKS):
        try:
            os.close(fd)
        except OSError:  # pragma: no cover
            pass
    _HELD_LOCKS.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_close_held_locks_in_child)


class FolderLock:
    """Exclusive lock of a result folder: ``.<name>.lock`` beside it with the owner's pid.

    The exclusion itself is an ``flock`` on the lock file, which the kernel releases when
    the owner dies however it dies, so a lock left behind by a killed process is stale by
    construction and is simply taken over (the message of a refused second process names
    the owner's pid).

    Parameters
    ----------
    folder : path
        The result folder (it need not exist).
    what : str
        How the folder was named on the command line (for messages).
    """

    def __init__(self, folder, what: str = "--out"):
        self.folder = Path(os.path.abspath(os.fspath(folder)))
        self.path = self.folder.parent / f".{self.folder.name}.lock"
        self.what = what
        self.fd = None
        self.stale = None

    def acquire(self) -> "FolderLock":
        import fcntl

        try:
            self.folder.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"{self.what} {self.folder}: cannot create {self.folder.parent} "
                              f"({exc.strerror or exc})") from None
        for _ in range(20):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666 & ~_umask())
            except OSError as exc:  # e.g. /proc or /sys, which access() calls writable for root
                raise ConfigError(f"{self.what} {self.folder}: cannot write in {self.folder.parent} "
                                  f"({exc.strerror or exc})") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                owner = os.pread(fd, 200, 0).decode(errors="replace").split()
                os.close(fd)
                pid = owner[0] if owner else "?"
                raise ConfigError(f"{self.what} {self.folder}: being written by another wm-casadi process "
                                  f"(pid {pid}, lock {self.path}); wait for it or choose another folder") from None
            # the owner before us may have removed the file between our open and our flock:
            # then we locked an orphan inode and must start over on the current file
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            old = os.pread(fd, 200, 0).decode(errors="replace").split()
            if old and old[0].isdigit():
                self.stale = int(old[0])  # a lock left by a process that died without removing it
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {_proc_start(os.getpid()) or '-'}\n".encode(), 0)
            self.fd = fd
            _HELD_LOCKS.add(fd)
            return self
        raise ConfigError(f"{self.what} {self.folder}: could not take the lock {self.path}")  # pragma: no cover

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            os.unlink(self.path)
        except FileNotFoundError:  # pragma: no cover
            pass
        _HELD_LOCKS.discard(self.fd)
        os.close(self.fd)
        self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, getattr(errno, "EOPNOTSUPP", errno.ENOTSUP)):
        return False
    raise OSError(err, os.strerror(err), str(a))


class ResultFolder:
    """Write a command's result files as one set: all of them or none, one run per folder.

    Construction checks the path (:func:`check_output_folder`) without writing anything,
    so the CLI creates it before computing. Entering takes the :class:`FolderLock`,
    removes leftovers of killed runs and returns a fresh temporary folder beside the
    target, ``.<name>.<random>.tmp``, into which the command writes. A normal exit
    replaces the target by it in one atomic rename (its old content is deleted
    afterwards); an exception (an error, an interrupt) deletes it and leaves the target
    as it was.

    Parameters
    ----------
    folder : path
        The result folder.
    what : str
        How the folder was named on the command line (for messages).
    info : dict, optional
        Written into the marker file ``.wm-casadi.json`` of the folder (command, config).
    """

    def __init__(self, folder, what: str = "--out", info: dict | None = None):
        self.folder = check_output_folder(folder, what)
        self.what = what
        self.info = dict(info or {})
        self.lock = FolderLock(self.folder, what)
        self.stage = None

    def _leftovers(self):
        """Temporary folders of earlier runs into this folder that were killed before their commit."""
        import re

        pat = re.compile(r"\." + re.escape(self.folder.name) + r"\.[A-Za-z0-9_]{8}\.tmp")
        for e in os.scandir(self.folder.parent):
            if pat.fullmatch(e.name) and e.is_dir(follow_symlinks=False):
                yield Path(e.path)

    def __enter__(self) -> Path:
        self.lock.acquire()
        try:
            parent, name = self.folder.parent, self.folder.name
            old = parent / f".{name}.old"
            if old.exists() and not self.folder.exists():
                # killed between the two renames of the fallback commit: the old run is the valid one
                os.rename(old, self.folder)
            for p in list(self._leftovers()) + ([old] if old.exists() else []):
                shutil.rmtree(p, ignore_errors=True)  # we hold the lock: nobody else writes these
            try:
                self.stage = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".tmp", dir=parent))
            except OSError as exc:
                raise ConfigError(f"{self.what} {self.folder}: cannot write in {parent} "
                                  f"({exc.strerror or exc})") from None
        except BaseException:
            self.lock.release()
            raise
        return self.stage

    def commit(self) -> Path:
        """Move the temporary folder into place (called by a normal exit of the ``with`` block)."""
        stage, target = self.stage, self.folder
        write_json(stage / MARKER, {**self.info, "pid": os.getpid(),
                                    "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                    "files": sorted(p.name for p in stage.iterdir())})
        os.chmod(stage, 0o777 & ~_umask())  # mkdtemp makes 0700
        if os.path.lexists(target):
            if _exchange(stage, target):
                shutil.rmtree(stage, ignore_errors=True)  # now holds the previous run
            else:
                old = target.parent / f".{target.name}.old"
                os.rename(target, old)
                os.rename(stage, target)
                shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(stage, target)
        self.stage = None
        return target

    def discard(self) -> None:
        if self.stage is not None:
            shutil.rmtree(self.stage, ignore_errors=True)
            self.stage = None

    def __exit__(self, etype, exc, tb):
        try:
            if etype is None:
                self.commit()
            else:
                self.discard()
        finally:
            self.lock.release()
        return False
