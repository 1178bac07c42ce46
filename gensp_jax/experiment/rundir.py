"""Run directories as places to write: checked before anything is built, one live writer at a
time, and no half-made tree left behind by an invocation that failed.

- `check_writable(path, field)`: a path that is a file, too long, or under a directory this
  process cannot write is refused with one line, before any compile (a probe file, not
  `os.access`: root passes `os.access` on a read-only mount too).
- `RunLock(run_dir)`: an exclusive `fcntl.flock` on the empty file `run_dir/.lock`. The kernel
  drops the lock when its process dies, so a stale lock file is simply taken over; a live
  holder (named from the kernel's lock table) makes a second writer stop with one line, having
  changed nothing.
- `created_dirs(path)`: makes `path` and its missing parents, and removes exactly those again
  if the block fails (not when the failure is another live writer: `RunInUse`).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import math
import os
import secrets
import shutil
import stat
import tempfile

from gensp_jax.errors import ConfigError
from gensp_jax.experiment.config import config_diff, training_identity

LOCK_FILE = ".lock"


def path_limits(path: str) -> tuple[int, int]:
    """(longest name, longest path) of the file system holding `path`'s nearest existing
    ancestor (POSIX defaults where it cannot say)."""
    existing = nearest_existing(path)
    try:
        return os.pathconf(existing, "PC_NAME_MAX"), os.pathconf(existing, "PC_PATH_MAX")
    except (OSError, ValueError):
        return 255, 4096


def nearest_existing(path: str) -> str:
    path = os.path.abspath(path)
    while not os.path.exists(path):
        path = os.path.dirname(path)
    return path


def can_write(directory: str) -> str | None:
    """None if a file can be created in `directory`, else why not (the OS's words)."""
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".write-probe-")
    except OSError as e:
        return e.strerror or str(e)
    os.close(fd)
    os.remove(probe)
    return None


def check_writable(path: str, field: str) -> None:
    """`path` can be a directory this process writes into: it is one already, or it can be made.
    Raises `ConfigError(field, ...)` naming the reason."""
    if not isinstance(path, str) or not path:
        raise ConfigError(field, f"must be a directory path, got {path!r}")
    absolute = os.path.abspath(path)
    name_max, path_max = path_limits(absolute)
    if len(absolute.encode()) >= path_max:
        raise ConfigError(field, f"path too long ({len(absolute.encode())} bytes; this file system allows "
                          f"{path_max - 1})")
    long = [p for p in absolute.split(os.sep) if len(p.encode()) > name_max]
    if long:
        raise ConfigError(field, f"the name {long[0][:40]}... is {len(long[0].encode())} bytes long; "
                          f"this file system allows {name_max}")
    existing = nearest_existing(absolute)
    if not os.path.isdir(existing):
        what = "is a file" if existing == absolute else f"lies under {existing}, which is a file"
        raise ConfigError(field, f"{path} {what}, not a directory")
    why = can_write(existing)
    if why is not None:
        what = "files in" if existing == absolute else f"{path} in"
        raise ConfigError(field, f"cannot create {what} {existing}: {why}")


def make_dirs(path: str) -> str | None:
    """Make `path` and its missing parents, one `os.mkdir` a level (so a directory that another
    process made meanwhile is not counted as ours); the topmost directory this call made, or None."""
    absolute = os.path.abspath(path)
    missing = []
    while not os.path.exists(absolute):
        missing.append(absolute)
        absolute = os.path.dirname(absolute)
    top = None
    for d in reversed(missing):
        try:
            os.mkdir(d)
        except FileExistsError:
            continue
        top = top or d
    return top


@contextlib.contextmanager
def created_dirs(path: str, keep_on: tuple[type[BaseException], ...] = ()):
    """Make `path` (and its missing parents); if the block raises, remove the directories this
    call made, whatever was written into them meanwhile, unless the failure is one of `keep_on`
    (a record worth keeping) or that another process holds the run (`RunInUse`: then they may
    be that process's)."""
    top = make_dirs(path)
    try:
        yield os.path.abspath(path)
    except (RunInUse, *keep_on):
        raise
    except BaseException:
        if top is not None:
            shutil.rmtree(top, ignore_errors=True)
        raise


class RunInUse(ConfigError):
    """A live process holds the run directory's lock."""


def lock_holder(path: str) -> str:
    """Who holds the flock on `path`: "process PID (its command line)" from the kernel's lock
    table (`/proc/locks`, Linux), else "another process". The lock file itself holds nothing,
    so a writer that is refused, or fails later, leaves every file of the run as it was."""
    try:
        st = os.stat(path)
        with open("/proc/locks") as f:
            table = f.read().splitlines()
    except OSError:
        return "another process"
    for line in table:
        fields = line.split()
        if len(fields) < 6 or fields[1] != "FLOCK":
            continue
        major, minor, inode = fields[5].split(":")
        if int(inode) == st.st_ino and os.makedev(int(major, 16), int(minor, 16)) == st.st_dev:
            pid = fields[4]
            try:
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    command = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            except OSError:
                command = ""
            return f"process {pid}" + (f" ({command[:160]})" if command else "")
    return "another process"


class RunLock:
    """The exclusive writer's lock of a run directory (which must exist): `with RunLock(d): ...`.
    On several hosts only the primary process writes, so only it takes the lock."""

    def __init__(self, run_dir: str):
        self.path = os.path.join(run_dir, LOCK_FILE)
        self.run_dir = run_dir
        self._fd = None

    def acquire(self) -> "RunLock":
        try:  # never through a link: a planted `.lock -> /etc/nologin` must not create that file
            fd = os.open(self.path, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as e:
            raise ConfigError("run_dir", f"{self.path} cannot be the lock file ({e.strerror}); a run directory's "
                              ".lock is a regular file: remove it") from None
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            os.close(fd)
            raise ConfigError("run_dir", f"{self.path} is not a regular file; remove it")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunInUse("run_dir", f"{self.run_dir} is in use by {lock_holder(self.path)}; wait for it to "
                           "finish or choose another run_dir") from None
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing drops the flock; the file stays (unlinking it races)
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def temp_path(path: str) -> str:
    """A hidden, unique temp file beside `path` (same directory: the rename is atomic)."""
    head, name = os.path.split(path)
    return os.path.join(head, f".{name}.{secrets.token_hex(4)}.tmp")


def _write_bytes(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]
    os.fsync(fd)


def write_files(directory: str, blobs: dict[str, bytes], overwrite: bool = True) -> None:
    """Write `{file name: content}` into `directory` atomically: each to a hidden temp file
    beside its destination, and once all are written `os.replace`d into place in order (put
    metadata last). Makes `directory` (and missing parents) now; on any error removes the temp
    files and the directories it made, and raises OSError whose filename is the destination's.
    Without `overwrite`, a destination that exists (or appeared meanwhile) is refused."""
    staged = []  # (temp path, destination)
    try:
        with created_dirs(directory):
            try:
                for name, data in blobs.items():
                    dest = os.path.join(directory, name)
                    try:
                        tmp = temp_path(dest)
                        fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)  # umask applies
                        staged.append((tmp, dest))
                        try:
                            _write_bytes(fd, data)
                        finally:
                            os.close(fd)
                    except OSError as e:
                        raise OSError(e.errno, e.strerror, dest) from None
                if not overwrite:
                    for _, dest in staged:
                        if os.path.lexists(dest):
                            raise FileExistsError(errno.EEXIST, "exists; pass --force to overwrite", dest)
                while staged:
                    tmp, dest = staged[0]
                    try:
                        os.replace(tmp, dest)
                    except OSError as e:
                        raise OSError(e.errno, e.strerror, dest) from None
                    staged.pop(0)
            finally:
                for tmp, _ in staged:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp)
    except OSError as e:
        raise OSError(e.errno, e.strerror, e.filename or directory) from None
    with contextlib.suppress(OSError):  # the renames durable (not every file system can)
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def finite_or_null(tree):
    """`tree` (JSON data) with every NaN or inf replaced by None: for files whose numbers may be
    undefined (an r^2 of constant data, the dissimilarity of duplicated tasks), written as JSON
    null rather than as the non-standard `NaN` / `Infinity`."""
    if isinstance(tree, float):
        return tree if math.isfinite(tree) else None
    if isinstance(tree, dict):
        return {k: finite_or_null(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [finite_or_null(v) for v in tree]
    return tree


def write_json(path: str, tree) -> None:
    """`tree` as strict JSON (`finite_or_null`), atomically."""
    write_text(path, json.dumps(finite_or_null(tree), indent=1, allow_nan=False))


def write_text(path: str, text: str) -> None:
    """`text` into `path` atomically (`write_files`)."""
    write_files(os.path.dirname(path) or ".", {os.path.basename(path): text.encode()})


# ----------------------------------------------------------------------------- a run's files


def read_config(run_dir: str) -> dict | None:
    """The run's stored `config.json` (None where there is none); a file that is not a JSON
    object is a one-line error."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        return None
    try:
        with open(path) as f:
            config = json.load(f)
    except (ValueError, UnicodeDecodeError, RecursionError) as e:  # RecursionError: nested 10^5 deep
        raise ConfigError("run_dir", f"{path} is not valid JSON ({str(e)[:100]}); the run directory is damaged") from None
    if not isinstance(config, dict):
        raise ConfigError("run_dir", f"{path} holds no config object")
    return config


def check_resumable(run_dir: str, config: dict) -> bool:
    """True if run_dir holds a run to resume; raises if it holds a different run."""
    saved = read_config(run_dir)
    if saved is None:
        return False
    diff = config_diff(training_identity(saved), training_identity(config))
    if diff:
        raise ConfigError("run_dir", f"{run_dir} holds a run with a different config (differs in: "
                          f"{', '.join(diff)}); choose a new run_dir")
    return True


def read_metrics(run_dir: str, up_to_step: int | None = None) -> list[dict]:
    """The rows of `metrics.jsonl` (up to `up_to_step`). A last line cut short (a kill while it
    was written) is dropped: the chunk it belonged to is not in any checkpoint either."""
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lines = [line for line in f if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i + 1 == len(lines):
                break
            raise ConfigError("run_dir", f"{path} line {i + 1} is not JSON; the metrics file is damaged") from None
        if not isinstance(row, dict) or not isinstance(row.get("step"), int):
            raise ConfigError("run_dir", f"{path} line {i + 1} is not a metrics row")
        rows.append(flat_row(row))
    return [r for r in rows if up_to_step is None or r["step"] <= up_to_step]


def flat_row(row: dict) -> dict:
    """A metrics row with flat keys (`generalist/task_3/return`): rows of runs written before
    the keys were flat (nested per population, per-task lists) are converted; flat ones pass."""
    out = {}
    for key, value in row.items():
        if not isinstance(value, dict):
            out[key] = value
            continue
        for name, v in value.items():
            if isinstance(v, list):
                what = {"per_task_return": "return"}.get(name, name)
                out.update({f"{key}/task_{i}/{what}": x for i, x in enumerate(v)})
                if name == "nonfinite":
                    out[f"{key}/nonfinite"] = sum(v)
            else:
                out[f"{key}/{name}"] = v
    return out


def write_metrics(run_dir: str, rows: list[dict]) -> None:
    write_text(os.path.join(run_dir, "metrics.jsonl"), "".join(json.dumps(r) + "\n" for r in rows))


def append_metrics(run_dir: str, row: dict) -> None:
    with open(os.path.join(run_dir, "metrics.jsonl"), "a") as f:
        f.write(json.dumps(row) + "\n")
