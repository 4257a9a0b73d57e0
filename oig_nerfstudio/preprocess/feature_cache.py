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
inconsistent shapes) or that was made from another image or other settings is reported by
:meth:`FeatureCache.lookup` with a reason, so the caller recomputes it (and warns).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Literal, Mapping, Optional, Union

import numpy as np

CACHE_FORMAT_VERSION = 1
"""Version of the entry layout; entries of another version are recomputed."""

LookupStatus = Literal["hit", "miss", "stale", "corrupt"]


class CacheWarning(UserWarning):
    """A cache entry was unusable (corrupt, or made with other settings) and is recomputed."""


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
    h.update(arr.tobytes())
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

    def __init__(self, cache_dir: Union[str, Path]):
        self.cache_dir = Path(cache_dir)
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
            return CacheLookup("corrupt", reason=f"{path.name} is unreadable ({type(err).__name__}: {err})")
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
    "FeatureCache",
    "canonical_settings",
    "image_digest",
    "make_key",
    "settings_digest",
]
