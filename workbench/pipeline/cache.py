"""The step cache: each step's result on disk, keyed by what it was computed from.

A step's key is the sha256 of (step function, its code version, its parameters as resolved, and
its inputs: each file's path and content hash, each upstream step's key). So an unchanged
pipeline finds every step; changing one parameter changes that step's key and, through it, the
keys of every step after it, and nothing else.

Entries are pickles (``<root>/<kk>/<key>.pkl``) with a JSON sidecar (step, wall time, when),
written atomically. A damaged entry counts as a miss. The root is ``--cache-dir``, else
``$WORKBENCH_CACHE_DIR``, else ``$XDG_CACHE_HOME/feedrate-twin`` (``~/.cache/feedrate-twin``);
deleting it is always safe.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import tempfile
from pathlib import Path
from typing import Any

from workbench.files import sha256_file


def default_cache_dir() -> Path:
    env = os.environ.get("WORKBENCH_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "feedrate-twin"


_HASHES: dict[tuple, str] = {}


def file_hash(path: Path) -> str:
    """sha256 of a file's content, remembered per (path, size, mtime) within the process."""
    st = path.stat()
    k = (str(path), st.st_size, st.st_mtime_ns)
    if k not in _HASHES:
        _HASHES[k] = sha256_file(path)
    return _HASHES[k]


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    return v


def step_key(step_function: str, code_version: str, params: dict, inputs: dict) -> str:
    """The cache key (hex sha256) of a step; ``inputs`` maps name -> file hash/upstream key (or lists)."""
    doc = {"step": step_function, "code": code_version, "params": _jsonable(params), "inputs": _jsonable(inputs)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


class StepCache:
    """Results by key under ``root`` (created on the first store)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)

    def _paths(self, key: str) -> tuple[Path, Path]:
        d = self.root / key[:2]
        return d / f"{key}.pkl", d / f"{key}.json"

    def load(self, key: str) -> tuple[bool, Any, dict]:
        """``(found, value, meta)``; a missing or unreadable entry is ``(False, None, {})``."""
        pkl, meta = self._paths(key)
        if not pkl.is_file():
            return False, None, {}
        try:
            with open(pkl, "rb") as f:
                value = pickle.load(f)
            info = json.loads(meta.read_text()) if meta.is_file() else {}
        except Exception:  # noqa: BLE001 - any damage (truncation, a class that moved) is a miss
            return False, None, {}
        return True, value, info

    def store(self, key: str, value: Any, meta: dict) -> None:
        pkl, meta_path = self._paths(key)
        pkl.parent.mkdir(parents=True, exist_ok=True)
        for path, data in ((pkl, pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)), (meta_path, json.dumps(meta, indent=1).encode())):
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                os.replace(tmp, path)
            except BaseException:
                if os.path.exists(tmp):
                    os.unlink(tmp)
                raise
