"""Files that appear complete or not at all: a temp name beside the target, renamed onto it on success.

A process killed mid-write leaves at most `<name>.tmp-<pid>-<thread>` behind, never a truncated file under
the real name; `remove_stale_temporaries` deletes what such a writer left once it is no longer running.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


@contextmanager
def atomic_path(path: Path):
    """Yield a temp path beside `path`; rename it onto `path` only if the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{threading.get_ident()}")  # one per writer
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_text_atomic(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json_atomic(path: Path, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# What a writer leaves while it works: atomic_path's `<name>.tmp-<pid>-<thread>`, a cache build's
# `<cache>.tmp-<pid>/` folder, and during a cache swap the previous cache as `<cache>.old-<pid>/`.
_TMP = re.compile(r"\.tmp-(\d+)(?:-\d+)?$")
_OLD = re.compile(r"^(.+)\.old-(\d+)$")


def _process_start(pid: int) -> float | None:
    """When process `pid` started (seconds since the epoch, from /proc), None where that is not known."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        boot = next(
            float(ln.split()[1]) for ln in Path("/proc/stat").read_text().splitlines() if ln.startswith("btime")
        )
        return boot + int(fields[19]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None


def writer_running(pid: int, mtime: float) -> bool:
    """Whether the process that wrote a file last modified at `mtime` may still be writing it: process
    `pid` runs and had started by then. A pid is reused (a restarted container's processes get the
    same small pids; this very process may have the pid of the one that was killed), so a process of
    that pid that started after the file was last written is another one."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # runs, as another user
        pass
    start = _process_start(pid)
    return start is None or start <= mtime + 1.0  # /proc's boot time has whole seconds


def _changed(path: Path, renamed: bool = False) -> float:
    """When `path` was last written (`renamed`: or moved, which a folder's mtime does not record)."""
    st = path.lstat()
    return max(st.st_mtime, st.st_ctime) if renamed else st.st_mtime


def remove_stale_temporaries(root: Path, recursive: bool = True, prefix: str = "") -> list[Path]:
    """Delete the temporaries under `root` (`recursive`: at any depth) whose writer is no longer
    running (`writer_running`), whatever its pid: `<name>.tmp-<pid>[-<thread>]` files and folders.
    A cache that a kill caught between the two renames of its swap is put back: a `<cache>.old-<pid>/`
    folder (holding a manifest.json) replaces a missing `<cache>`, and is deleted where `<cache>` exists.
    `prefix`: only names that start with it (e.g. a cache's, beside it). -> the paths removed or put back."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = []
    for folder, dirs, files in os.walk(root):
        here = Path(folder)
        for name in sorted(dirs):
            if not name.startswith(prefix):
                continue
            path = here / name
            tmp, old = _TMP.search(name), _OLD.match(name)
            if (tmp or (old and (path / "manifest.json").is_file())) and not path.is_symlink():
                dirs.remove(name)  # never walk into a temporary
                pid = int(tmp.group(1)) if tmp else int(old.group(2))
                if writer_running(pid, _changed(path, renamed=not tmp)):
                    continue
                target = None if tmp else here / old.group(1)
                if target is not None and not target.exists():
                    os.replace(path, target)
                    log.info("%s: put back from %s (a cache swap was cut off)", target, name)
                else:
                    shutil.rmtree(path, ignore_errors=True)
                found.append(path)
        for name in files:
            if not name.startswith(prefix):
                continue
            tmp = _TMP.search(name)
            path = here / name
            if tmp and not writer_running(int(tmp.group(1)), _changed(path)):
                path.unlink(missing_ok=True)
                found.append(path)
        if not recursive:
            break
    if found:
        log.info(
            "removed %d temporary file(s) or folder(s) an interrupted run left under %s: %s",
            len(found),
            root,
            ", ".join(str(p.relative_to(root)) for p in found[:8]),
        )
    return found
