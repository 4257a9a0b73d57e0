"""Every training image must decode before training starts.

nerfstudio decodes the images once training has begun, inside a thread pool: a damaged file (a
truncated PNG or JPEG, a copy cut short) then ends the run with a long traceback that names no
file. :func:`check_images_decode` decodes every image first, as nerfstudio will (PIL, fully), in
parallel threads (PIL's decoders release the GIL), and raises one :class:`DamagedImagesError`
naming every file that fails and what to do.

Images that decoded are remembered in a small JSON file (:data:`DECODED_CACHE_NAME`, in the
scene's ``oig_cache/`` folder) by path, size and modification time, so a second run checks only
new or changed files. The file is written only when the folder can be written; without it every
run decodes everything again, which is slower but gives the same answer.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from oig_nerfstudio.progress import loop_progress

DECODED_CACHE_NAME = "decoded_images.json"
"""File (in ``<data>/oig_cache``) that remembers the images that decoded, by path, size and mtime."""
CACHE_VERSION = 1
"""Version of that file's layout (a file of another version is ignored and rewritten)."""
UNSUPPORTED_MODES = {"LA": "grey + alpha", "La": "grey + alpha", "PA": "palette + alpha"}
"""PIL image modes nerfstudio cannot train on (it needs 1, 3 or 4 channels), with a description."""


class DamagedImagesError(ValueError):
    """Images that do not decode; the message names them and says what to do."""


def _identity(path: Path) -> Tuple[int, int]:
    st = path.stat()
    return int(st.st_size), int(st.st_mtime_ns)


def decode_problem(path: Path) -> Optional[str]:
    """Why ``path`` cannot be trained on (it does not decode fully, or has two channels), or None."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            im.load()
            mode = im.mode
    except Exception as err:  # PIL raises OSError, SyntaxError, ValueError, ... on damaged files
        return f"{type(err).__name__}: {err}" if str(err) else type(err).__name__
    if mode in UNSUPPORTED_MODES:
        return f"it has two channels ({UNSUPPORTED_MODES[mode]}, PIL mode {mode}); save it as RGB or RGBA"
    return None


def _read_cache(path: Optional[Path]) -> Dict[str, List[int]]:
    if path is None or not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(data.get("images"), dict):
        return {}
    return data["images"]


def _write_cache(path: Path, images: Dict[str, List[int]]) -> bool:
    """Write atomically (a temporary file renamed over it); False when the folder cannot be written."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps({"version": CACHE_VERSION, "images": images}))
        os.replace(tmp, path)
        return True
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return False


def check_images_decode(paths: Sequence[Path], cache_file: Optional[Path] = None, workers: Optional[int] = None,
                        progress: bool = True) -> int:
    """Decode every image not remembered as good in ``cache_file``; raise naming those that fail.

    Args:
        paths: the image files (they must exist; missing files are the caller's check).
        cache_file: the JSON file remembering good images (None: remember nothing).
        workers: decoding threads (default: one per CPU core, at most 16).
        progress: show the progress of the decoding (a bar on a terminal, plain lines in a log).

    Returns:
        how many images were decoded (0 when every one was remembered).

    Raises:
        DamagedImagesError: naming each file that does not decode and why, and what to do.
    """
    paths = [Path(p) for p in paths]
    known = _read_cache(cache_file)
    todo, idents = [], {}
    for p in paths:
        key = str(p.resolve())
        try:
            idents[key] = list(_identity(p))
        except OSError:
            continue  # a missing file is reported by the caller's existence check
        if known.get(key) != idents[key]:
            todo.append(p)
    if not todo:
        return 0
    threads = workers if workers is not None else max(1, min(16, os.cpu_count() or 1))
    problems: List[Tuple[Path, str]] = []
    with loop_progress("Checking that the images decode", len(todo), enabled=progress and len(todo) > 50,
                       unit="images") as advance, ThreadPoolExecutor(max_workers=threads) as pool:
        for p, problem in zip(todo, pool.map(decode_problem, todo)):
            advance()
            key = str(p.resolve())
            if problem is None:
                known[key] = idents[key]
            else:
                known.pop(key, None)
                problems.append((p, problem))
    if cache_file is not None:
        _write_cache(cache_file, known)  # the good ones are remembered even when others fail
    if problems:
        shown = "\n".join(f"  {p}: {why}" for p, why in problems[:10])
        more = f"\n  ... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise DamagedImagesError(
            f"{len(problems)} image(s) cannot be used for training:\n"
            f"{shown}{more}\nReplace each with an intact copy (copy or export it again), or remove its frame from "
            "the poses (transforms.json, or the COLMAP model), then run the same command again"
        )
    return len(todo)


__all__ = ["CACHE_VERSION", "DECODED_CACHE_NAME", "DamagedImagesError", "check_images_decode", "decode_problem"]
