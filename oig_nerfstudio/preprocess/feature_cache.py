"""Per-image cache of the preprocessing results (mask map, local and context features).

One file per image, ``<cache_dir>/<safe name>-<hash of the name>.npz``, holding:

- ``mask_map``: [H, W] int16 (int32 when an image has more than 32767 masks), -1 = no mask;
- ``local`` and ``context``: [N, D] float16, stored *separately* so the fusion weight alpha can
  change without recomputing anything (alpha is not part of the key); either may be absent;
- ``scores``: [N] float32;
- ``meta``: UTF-8 JSON with the key, the settings it was made from and the image size.

The key (:func:`make_key`) is a SHA-256 of the image's pixels (:func:`image_digest`) and of every
setting that changes the result (:func:`settings_digest`; the caller decides what goes in,
see :func:`oig_nerfstudio.preprocess.per_image.cache_settings`), including a code version constant.

Writes are atomic: the entry is written to a temporary file in the same folder, flushed, fsynced
and moved into place with ``os.replace``, so an interrupted run leaves either the old entry, the new
one, or none -- never a half-written file under the entry's name -- and a re-run resumes with the
images not yet cached. An entry that cannot be read (truncated, not an npz, missing arrays,
inconsistent shapes, NaN or infinite values) or that was made from another image or other
settings is reported by :meth:`FeatureCache.lookup` with a reason naming the file, so the caller
recomputes it (and warns). Entry files get the permissions the umask gives new files (0644 or 0664
under the usual umasks), so a cache folder can be shared.

Several processes may fill one cache (two trainings on the same data folder): the one that computes
an entry holds a lock file, ``.<entry stem>.lock`` (created with ``O_EXCL``, holding its pid, host
and start time, refreshed while it works), and the others wait for the entry instead of computing it
again (:meth:`FeatureCache.try_lock`). The lock of a process that died, or one not refreshed for
:attr:`FeatureCache.LOCK_STALE_SECONDS`, is taken over.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import socket
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Literal, Mapping, Optional, Union

import numpy as np

CACHE_FORMAT_VERSION = 1
"""Version of the entry layout; entries of another version are recomputed."""

LookupStatus = Literal["hit", "miss", "stale", "corrupt"]


class CacheWarning(UserWarning):
    """A cache entry was unusable (corrupt, or made with other settings) and is recomputed."""


def current_umask() -> int:
    """The process's umask (read from /proc where it can be, so it is never changed, even briefly)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def image_digest(image: Any) -> str:
    """SHA-256 of an image's pixels, shape and dtype.

    Args:
        image: [H, W, C] numpy array or torch tensor (any device).
    """
    if hasattr(image, "detach"):  # torch tensor
        image = image.detach().cpu().numpy()
    arr = np.ascontiguousarray(np.asarray(image))
    h = hashlib.sha256()
    h.update(f"{arr.shape}|{arr.dtype.str}|".encode())
    h.update(arr.reshape(-1).view(np.uint8))  # the pixels' bytes (arr.tobytes()), without copying them
    return h.hexdigest()


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return value


def canonical_settings(settings: Mapping[str, Any]) -> str:
    """Deterministic JSON text of a settings mapping (sorted keys, floats by repr)."""
    return json.dumps(_jsonable(dict(settings)), sort_keys=True, separators=(",", ":"))


def settings_digest(settings: Mapping[str, Any]) -> str:
    """SHA-256 of :func:`canonical_settings`."""
    return hashlib.sha256(canonical_settings(settings).encode()).hexdigest()


def make_key(image_hash: str, settings: Mapping[str, Any]) -> str:
    """Cache key of one image under some settings."""
    return hashlib.sha256(f"v{CACHE_FORMAT_VERSION}|{image_hash}|{settings_digest(settings)}".encode()).hexdigest()


@dataclass
class CacheEntry:
    """The cached result of one image."""

    mask_map: np.ndarray
    """[H, W] int32, -1 = no mask, ids 0..N-1."""
    local: Optional[np.ndarray]
    """[N, D] float32 local features, or None if not computed."""
    context: Optional[np.ndarray]
    """[N, D] float32 context features, or None if not computed."""
    scores: np.ndarray
    """[N] float32 mask scores (stability x predicted IoU)."""
    meta: Dict[str, Any] = field(default_factory=dict)
    """Key, settings, image size and anything else the writer adds."""

    @property
    def num_masks(self) -> int:
        return int(self.scores.shape[0])

    def validate(self) -> None:
        """Raise ValueError when the arrays are inconsistent."""
        if self.mask_map.ndim != 2:
            raise ValueError(f"mask_map must be [H, W], got {self.mask_map.shape}")
        n = self.num_masks
        if self.scores.ndim != 1:
            raise ValueError(f"scores must be [N], got {self.scores.shape}")
        if self.mask_map.size and (self.mask_map.min() < -1 or self.mask_map.max() >= n):
            raise ValueError(f"mask_map ids {self.mask_map.min()}..{self.mask_map.max()} do not fit N = {n}")
        dims = set()
        for name in ("local", "context"):
            arr = getattr(self, name)
            if arr is None:
                continue
            if arr.ndim != 2 or arr.shape[0] != n:
                raise ValueError(f"{name} features must be [N = {n}, D], got {arr.shape}")
            dims.add(arr.shape[1])
        if len(dims) > 1:
            raise ValueError(f"local and context features differ in width: {sorted(dims)}")


@dataclass
class CacheLookup:
    """What :meth:`FeatureCache.lookup` found."""

    status: LookupStatus
    """hit (usable entry), miss (no entry), stale (other image/settings) or corrupt (unreadable)."""
    entry: Optional[CacheEntry] = None
    """The entry on a hit."""
    reason: str = ""
    """Why an entry was not usable."""


_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class EntryLock:
    """A process's claim on one cache entry (see :meth:`FeatureCache.try_lock`)."""

    name: str
    """The image name."""
    path: Path
    """The lock file."""
    token: str
    """Unique id written into the lock file, so a process only removes its own lock."""


def _read_text(path: Path) -> Optional[str]:
    try:
        return path.read_text()
    except (OSError, UnicodeDecodeError):
        return None


def _process_start(pid: int) -> Optional[int]:
    """Start time of a process in clock ticks since boot (Linux /proc), to tell a reused pid apart; None elsewhere."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def _process_alive(pid: int, start: Optional[int]) -> bool:
    """Whether process ``pid`` of this machine runs (and is the one that started at ``start``, where known)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    except OSError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        if fields[0] in ("Z", "X"):  # exited, not yet reaped
            return False
        if start is not None and int(fields[19]) != int(start):
            return False  # the pid was reused by another process
    except (OSError, IndexError, ValueError):
        pass
    return True


class FeatureCache:
    """A folder of per-image entries.

    Args:
        cache_dir: the folder (created if missing), e.g. ``<data>/oig_cache``.

    Example:
        >>> cache = FeatureCache(data_dir / "oig_cache")
        >>> key = make_key(image_digest(image), settings)
        >>> found = cache.lookup("frame_00001.png", key)
        >>> if found.status != "hit":
        ...     cache.save("frame_00001.png", key, CacheEntry(mask_map, local, context, scores))
    """

    TEMP_SUFFIX = ".tmp"
    STALE_TEMP_SECONDS = 3600.0
    LOCK_SUFFIX = ".lock"
    LOCK_HEARTBEAT_SECONDS = 10.0
    """How often a holder refreshes the modification time of its locks."""
    LOCK_STALE_SECONDS = 120.0
    """A lock not refreshed for this long is abandoned (its holder hung, or died on another machine)."""

    def __init__(self, cache_dir: Union[str, Path]):
        self.cache_dir = Path(cache_dir)
        self._held: Dict[str, EntryLock] = {}
        self._held_guard = threading.Lock()
        self._heartbeat: Optional[threading.Thread] = None
        try:
            self.cache_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise OSError(f"cannot create the feature cache folder {self.cache_dir}: {err}; choose a writable folder") from err
        self._remove_stale_temporaries()

    def path_for(self, name: str) -> Path:
        """Entry file of an image name (readable part + hash of the exact name, so names never collide)."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"image names must be non-empty strings, got {name!r}")
        safe = _SAFE.sub("_", name).strip("._")[-80:] or "image"
        return self.cache_dir / f"{safe}-{hashlib.sha1(name.encode()).hexdigest()[:12]}.npz"

    # ----------------------------------------------------------------------------------------------
    def lookup(self, name: str, key: str, need_local: bool = False, need_context: bool = False) -> CacheLookup:
        """Find the entry of an image.

        Args:
            name: the image's stable name.
            key: :func:`make_key` of the image and the current settings.
            need_local / need_context: an entry lacking these features is stale.

        Returns:
            a :class:`CacheLookup`; never raises for a bad entry.
        """
        path = self.path_for(name)
        if not path.exists():
            return CacheLookup("miss")
        try:
            entry = self._read(path)
        except Exception as err:  # anything a damaged file can raise
            return CacheLookup("corrupt", reason=f"{path} is unreadable ({type(err).__name__}: {err})")
        if entry.meta.get("format") != CACHE_FORMAT_VERSION:
            return CacheLookup("stale", reason=f"{path.name} has cache format {entry.meta.get('format')}, not {CACHE_FORMAT_VERSION}")
        if entry.meta.get("key") != key:
            return CacheLookup("stale", reason=f"{path.name} was made from another image or with other settings")
        if need_local and entry.local is None:
            return CacheLookup("stale", reason=f"{path.name} has no local features (made with compute_local=False)")
        if need_context and entry.context is None:
            return CacheLookup("stale", reason=f"{path.name} has no context features (made with compute_context=False)")
        return CacheLookup("hit", entry=entry)

    def load(self, name: str, key: str) -> Optional[CacheEntry]:
        """The entry on a hit, else None (warning with :class:`CacheWarning` on stale/corrupt entries)."""
        import warnings

        found = self.lookup(name, key)
        if found.status in ("stale", "corrupt"):
            warnings.warn(f"feature cache entry of {name!r} is {found.status}: {found.reason}; recomputing it", CacheWarning, stacklevel=2)
        return found.entry

    def save(self, name: str, key: str, entry: CacheEntry) -> Path:
        """Write an entry atomically (temporary file + fsync + os.replace) and return its path."""
        entry.validate()
        n = entry.num_masks
        map_dtype = np.int16 if n <= np.iinfo(np.int16).max else np.int32
        meta = dict(entry.meta)
        meta.update(format=CACHE_FORMAT_VERSION, key=key, name=name, num_masks=n)
        arrays: Dict[str, np.ndarray] = {
            "mask_map": entry.mask_map.astype(map_dtype),
            "scores": entry.scores.astype(np.float32),
            "meta": np.frombuffer(json.dumps(_jsonable(meta), sort_keys=True).encode(), dtype=np.uint8),
        }
        if entry.local is not None:
            arrays["local"] = entry.local.astype(np.float16)
        if entry.context is not None:
            arrays["context"] = entry.context.astype(np.float16)
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        path = self.path_for(name)
        fd, tmp = tempfile.mkstemp(dir=self.cache_dir, prefix=f".{path.stem}.", suffix=self.TEMP_SUFFIX)
        try:
            os.fchmod(fd, 0o666 & ~current_umask())  # mkstemp makes 0600; entries follow the umask, as other files
            with os.fdopen(fd, "wb") as f:
                f.write(buffer.getvalue())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        self._fsync_dir()
        return path

    # ----------------------------------------------------------------------------------------------
    # locks: several processes (two trainings on one data folder) share the cache; an entry being
    # computed by one is waited for by the others instead of being computed twice
    # ----------------------------------------------------------------------------------------------
    def lock_path(self, name: str) -> Path:
        """Lock file of an image's entry (``.<entry stem>.lock`` beside the entry)."""
        return self.cache_dir / f".{self.path_for(name).stem}{self.LOCK_SUFFIX}"

    def try_lock(self, name: str, take_over: bool = False) -> Optional["EntryLock"]:
        """Claim an image's entry for computing it.

        The lock file is created with ``O_EXCL`` and holds this process's id, host and start time.
        While this process holds locks, a background thread refreshes their modification times.

        Args:
            name: the image's name.
            take_over: take the lock even from a live holder (a caller that waited long enough).

        Returns:
            the lock (release it with :meth:`release` once the entry is saved), or None when another
            live process holds it. A lock whose holder is dead, or that has not been refreshed for
            :attr:`LOCK_STALE_SECONDS`, is taken over.
        """
        path = self.lock_path(name)
        for _ in range(5):
            lock = self._create_lock(name, path)
            if lock is not None:
                return lock
            text = _read_text(path)
            if text is None:  # released in the meantime: try again
                continue
            if not take_over and self._lock_is_live(path, text):
                return None
            self._break_lock(path, text)
        return None

    def holder(self, name: str) -> Optional[Dict[str, Any]]:
        """Who holds an image's lock (pid, host, ...) while the lock is live; None when free, stale or dead."""
        path = self.lock_path(name)
        text = _read_text(path)
        if text is None or not self._lock_is_live(path, text):
            return None
        try:
            return dict(json.loads(text))
        except (ValueError, TypeError):
            return {}

    def release(self, lock: "EntryLock") -> None:
        """Give a lock back (removes its file if it is still this lock's)."""
        with self._held_guard:
            self._held.pop(lock.token, None)
        text = _read_text(lock.path)
        if text is not None and lock.token in text:
            try:
                lock.path.unlink()
            except OSError:
                pass

    def _create_lock(self, name: str, path: Path) -> Optional["EntryLock"]:
        token = uuid.uuid4().hex
        info = {"pid": os.getpid(), "host": socket.gethostname(), "process_start": _process_start(os.getpid()),
                "created": time.time(), "token": token}
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            return None
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(info))
        lock = EntryLock(name=name, path=path, token=token)
        with self._held_guard:
            self._held[token] = lock
            if self._heartbeat is None:
                self._heartbeat = threading.Thread(target=self._refresh_locks, name="oig-cache-locks", daemon=True)
                self._heartbeat.start()
        return lock

    def _refresh_locks(self) -> None:
        while True:
            time.sleep(self.LOCK_HEARTBEAT_SECONDS)
            with self._held_guard:
                paths = [lock.path for lock in self._held.values()]
                if not paths:
                    self._heartbeat = None
                    return
            for path in paths:
                try:
                    os.utime(path)
                except OSError:
                    pass

    def _lock_is_live(self, path: Path, text: str) -> bool:
        try:
            age = time.time() - path.stat().st_mtime
        except OSError:
            return False
        if age > self.LOCK_STALE_SECONDS:
            return False
        try:
            info = json.loads(text)
            pid, host = int(info["pid"]), str(info["host"])
        except (ValueError, TypeError, KeyError):
            return age < 5.0  # being written right now, or left empty by a crash
        if host != socket.gethostname():
            return True  # another machine's process: only its refreshes tell that it lives
        return _process_alive(pid, info.get("process_start"))

    def _break_lock(self, path: Path, text: str) -> None:
        """Remove an abandoned lock, unless another process replaced it meanwhile."""
        grave = path.with_name(f"{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.broken")
        try:
            os.rename(path, grave)  # atomic: of several processes breaking the same lock, one succeeds
        except OSError:
            return
        if _read_text(grave) != text:  # a fresh lock took its place between the read and the rename
            try:
                os.link(grave, path)  # put it back (never over a newer one)
            except OSError:
                pass
        try:
            grave.unlink()
        except OSError:
            pass

    # ----------------------------------------------------------------------------------------------
    @staticmethod
    def _read(path: Path) -> CacheEntry:
        with np.load(path, allow_pickle=False) as data:
            names = set(data.files)
            missing = {"mask_map", "scores", "meta"} - names
            if missing:
                raise KeyError(f"missing arrays {sorted(missing)}")
            meta = json.loads(bytes(data["meta"]).decode())
            entry = CacheEntry(
                mask_map=data["mask_map"].astype(np.int32),
                local=data["local"].astype(np.float32) if "local" in names else None,
                context=data["context"].astype(np.float32) if "context" in names else None,
                scores=data["scores"].astype(np.float32),
                meta=meta,
            )
        entry.validate()
        for name in ("local", "context", "scores"):
            arr = getattr(entry, name)
            if arr is not None and arr.size and not np.isfinite(arr).all():
                bad = np.flatnonzero(~np.isfinite(arr.reshape(arr.shape[0], -1)).all(axis=1))
                raise ValueError(f"{name} holds NaN or infinite values (row {int(bad[0])}, {bad.size} row(s))")
        return entry

    def _fsync_dir(self) -> None:
        try:
            fd = os.open(self.cache_dir, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:
            pass
        finally:
            os.close(fd)

    def _remove_stale_temporaries(self) -> None:
        """Delete temporary files of interrupted writes older than an hour (younger ones may be in use)."""
        now = time.time()
        for tmp in self.cache_dir.glob(f".*{self.TEMP_SUFFIX}"):
            try:
                if now - tmp.stat().st_mtime > self.STALE_TEMP_SECONDS:
                    tmp.unlink()
            except OSError:
                pass


__all__ = [
    "CACHE_FORMAT_VERSION",
    "CacheEntry",
    "CacheLookup",
    "CacheWarning",
    "EntryLock",
    "FeatureCache",
    "current_umask",
    "canonical_settings",
    "image_digest",
    "make_key",
    "settings_digest",
]
