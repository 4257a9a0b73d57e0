"""Where the pretrained SAM and CLIP weights come from, and one clear error when they are missing.

**SAM.** The official checkpoints (``sam_vit_h_4b8939.pth`` for ``vit_h``, LangSplat's choice;
``sam_vit_l_0b3195.pth``, ``sam_vit_b_01ec64.pth``) are looked up, in order, in:

1. the path given explicitly (``PreprocessConfig.sam_checkpoint``), which must exist;
2. ``$OIG_WEIGHTS_DIR/<file>`` when that variable is set;
3. ``~/.cache/oig_nerfstudio/<file>``.

Nothing is downloaded automatically; the error names the file, the folders searched and the
download URL.

**CLIP.** open_clip's own sources: for a pretrained tag with a Hugging Face hub repository, the
hub cache (``$HF_HUB_CACHE``, else ``$HF_HOME/hub``, else ``~/.cache/huggingface/hub``); for a
tag with a plain URL, ``~/.cache/clip``; or a local checkpoint file given explicitly
(``PreprocessConfig.clip_checkpoint``). The cache is checked without any network access first.
When the weights are not cached, a download is attempted only if the hub is not switched off
(``HF_HUB_OFFLINE``) and a 2-second connection test to it succeeds; otherwise one error says what
is missing, which hub repository holds it and how to fetch it.

:func:`check_weights` runs every check of a :class:`~oig_nerfstudio.preprocess.per_image.PreprocessConfig`
at once (no model is built; seconds at most) and raises a single :class:`WeightsNotFoundError`
listing everything missing, so a datamanager can call it before training starts.
"""

from __future__ import annotations

import os
import socket
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional
from urllib.parse import urlparse

WEIGHTS_DIR_ENV = "OIG_WEIGHTS_DIR"
"""Environment variable naming an extra folder holding SAM checkpoints."""
DEFAULT_WEIGHTS_DIR = Path("~/.cache/oig_nerfstudio")
"""Default folder of SAM checkpoints."""
CLIP_URL_CACHE = Path("~/.cache/clip")
"""Where open_clip keeps weights of tags that have a plain URL (open_clip's own default)."""


@dataclass(frozen=True)
class SamCheckpoint:
    """An official SAM checkpoint."""

    filename: str
    """File name of the checkpoint."""
    url: str
    """Where to download it."""


SAM_CHECKPOINTS: Dict[str, SamCheckpoint] = {
    "vit_h": SamCheckpoint("sam_vit_h_4b8939.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_h_4b8939.pth"),
    "vit_l": SamCheckpoint("sam_vit_l_0b3195.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_l_0b3195.pth"),
    "vit_b": SamCheckpoint("sam_vit_b_01ec64.pth", "https://dl.fbaipublicfiles.com/segment_anything/sam_vit_b_01ec64.pth"),
}


class WeightsNotFoundError(FileNotFoundError):
    """Pretrained weights are missing; the message says which and how to provide them."""


def weights_dirs() -> List[Path]:
    """Folders searched for SAM checkpoints, in order ($OIG_WEIGHTS_DIR, then ~/.cache/oig_nerfstudio)."""
    dirs = []
    env = os.environ.get(WEIGHTS_DIR_ENV)
    if env:
        dirs.append(Path(env).expanduser())
    dirs.append(DEFAULT_WEIGHTS_DIR.expanduser())
    return dirs


NS_TRAIN_FLAGS = "--pipeline.datamanager.preprocess."
"""Prefix of the preprocessing options on ns-train's command line (the ``flags`` of :func:`check_weights`)."""


def _option(name: str, flags: Optional[str], value: str) -> str:
    """How a user sets a PreprocessConfig field: ``--<prefix>sam-checkpoint PATH`` on a command line (``flags``
    is the prefix), ``sam_checkpoint=PATH`` in Python."""
    if flags is None:
        return f"{name}={value}"
    return f"{flags}{name.replace('_', '-')} {value}"


def _sam_problem(model_type: str, checkpoint: Optional[Path], flags: Optional[str] = None) -> Optional[str]:
    if model_type not in SAM_CHECKPOINTS:
        return f"unknown SAM model type {model_type!r}; use one of {sorted(SAM_CHECKPOINTS)}"
    official = SAM_CHECKPOINTS[model_type]
    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        if path.is_file():
            return None
        return (
            f"SAM {model_type} checkpoint {path} does not exist. Pass the path of the file "
            f"({_option('sam_checkpoint', flags, 'PATH')}), or download {official.url} (e.g. `wget {official.url}`)."
        )
    for folder in weights_dirs():
        if (folder / official.filename).is_file():
            return None
    searched = ", ".join(str(d) for d in weights_dirs())
    target = weights_dirs()[0]
    return (
        f"SAM {model_type} checkpoint {official.filename} not found (searched: {searched}). Download it "
        f"from {official.url} into one of those folders (e.g. `mkdir -p {target} && wget -P {target} "
        f"{official.url}`), set ${WEIGHTS_DIR_ENV} to the folder holding it, or pass its path "
        f"({_option('sam_checkpoint', flags, 'PATH')})."
    )


def resolve_sam_checkpoint(model_type: str = "vit_h", checkpoint: Optional[Path] = None) -> Path:
    """The SAM checkpoint file to load.

    Args:
        model_type: ``vit_h``, ``vit_l`` or ``vit_b``.
        checkpoint: an explicit path (must exist), or None to look the official file up.

    Returns:
        an existing file path.

    Raises:
        WeightsNotFoundError: naming the file, the folders searched and the download URL.
    """
    problem = _sam_problem(model_type, checkpoint)
    if problem is not None:
        raise WeightsNotFoundError(problem)
    if checkpoint is not None:
        return Path(checkpoint).expanduser()
    name = SAM_CHECKPOINTS[model_type].filename
    return next(d / name for d in weights_dirs() if (d / name).is_file())


def file_identity(path: Path) -> str:
    """A cheap identity of a weights file for cache keys: its name and size in bytes."""
    path = Path(path).expanduser()
    try:
        return f"{path.name}:{path.stat().st_size}"
    except OSError as err:
        raise WeightsNotFoundError(f"weights file {path} does not exist ({err}); pass an existing file") from err


# --------------------------------------------------------------------------------------------------
# Hugging Face hub helpers (read the environment at call time, so tests and users can redirect them)


def hub_offline() -> bool:
    """Whether ``HF_HUB_OFFLINE`` switches the Hugging Face hub off."""
    return os.environ.get("HF_HUB_OFFLINE", "").strip().upper() in ("1", "ON", "YES", "TRUE")


def hf_cache_dir() -> Path:
    """The Hugging Face hub cache folder ($HF_HUB_CACHE, else $HF_HOME/hub, else huggingface_hub's default)."""
    if os.environ.get("HF_HUB_CACHE"):
        return Path(os.environ["HF_HUB_CACHE"]).expanduser()
    if os.environ.get("HF_HOME"):
        return Path(os.environ["HF_HOME"]).expanduser() / "hub"
    try:
        from huggingface_hub import constants

        return Path(constants.HF_HUB_CACHE)
    except ImportError:  # pragma: no cover - huggingface_hub comes with open_clip
        return Path("~/.cache/huggingface/hub").expanduser()


def hub_reachable(timeout: float = 2.0) -> bool:
    """A quick TCP connection test to the hub (or to the HTTPS proxy when one is set).

    Runs in a thread so a hanging name lookup cannot stall longer than ``timeout``.
    """
    proxy = os.environ.get("HTTPS_PROXY") or os.environ.get("https_proxy")
    url = urlparse(proxy if proxy else os.environ.get("HF_ENDPOINT", "https://huggingface.co"))
    host = url.hostname
    port = url.port or (443 if url.scheme in ("https", "") else 80)
    if not host:
        return False
    result = {"ok": False}

    def probe() -> None:
        try:
            with socket.create_connection((host, port), timeout=timeout):
                result["ok"] = True
        except OSError:
            pass

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout + 0.5)
    return result["ok"]


# --------------------------------------------------------------------------------------------------
# CLIP


@dataclass
class ClipSource:
    """Where the weights of one open_clip model + tag are (or would come from)."""

    model_name: str
    """open_clip model name."""
    pretrained: str
    """open_clip pretrained tag ('' for an explicit file)."""
    path: Optional[Path]
    """The local weights file, None when it still has to be downloaded."""
    tag_cfg: Dict[str, Any]
    """open_clip's pretrained config of the tag (mean/std, quick_gelu, hub id), {} for a file."""
    description: str
    """Human-readable origin (hub repo id or URL), for messages."""


def _hub_candidates(hf_hub: str) -> List[str]:
    from open_clip.constants import HF_SAFE_WEIGHTS_NAME, HF_WEIGHTS_NAME

    _, filename = os.path.split(hf_hub)
    filename = filename or HF_WEIGHTS_NAME
    names = []
    if filename == HF_WEIGHTS_NAME:
        names.append(HF_SAFE_WEIGHTS_NAME)
    elif filename.endswith((".bin", ".pth")):
        names.append(filename[:-4] + ".safetensors")
    names.append(filename)
    return names


def _clip_lookup(model_name: str, pretrained: str, checkpoint: Optional[Path]) -> ClipSource:
    """Find CLIP weights without any network access; raises only for unknown names."""
    import open_clip

    if checkpoint is not None:
        path = Path(checkpoint).expanduser()
        return ClipSource(model_name, "", path if path.is_file() else None, {}, f"file {path}")
    if model_name not in open_clip.list_models():
        raise WeightsNotFoundError(
            f"open_clip has no model {model_name!r}; known models include "
            f"{', '.join(sorted(open_clip.list_models())[:12])}, ... (open_clip.list_models())"
        )
    cfg = open_clip.get_pretrained_cfg(model_name, pretrained)
    if not cfg:
        raise WeightsNotFoundError(
            f"open_clip model {model_name!r} has no pretrained tag {pretrained!r}; its tags are "
            f"{open_clip.list_pretrained_tags_by_model(model_name)}"
        )
    hf_hub = cfg.get("hf_hub", "")
    if hf_hub:
        from huggingface_hub import try_to_load_from_cache

        repo_id = os.path.split(hf_hub)[0]
        for name in _hub_candidates(hf_hub):
            found = try_to_load_from_cache(repo_id, name, cache_dir=str(hf_cache_dir()))
            if isinstance(found, str) and os.path.isfile(found):
                return ClipSource(model_name, pretrained, Path(found), cfg, f"hub repo {repo_id}")
        return ClipSource(model_name, pretrained, None, cfg, f"hub repo {repo_id}")
    url = cfg.get("url", "")
    local = CLIP_URL_CACHE.expanduser() / os.path.basename(url)
    return ClipSource(model_name, pretrained, local if local.is_file() else None, cfg, url)


def _clip_missing_message(src: ClipSource, reason: str, flags: Optional[str] = None) -> str:
    local = f"or pass a local checkpoint file ({_option('clip_checkpoint', flags, 'PATH')})"
    if not src.pretrained:
        return (
            f"CLIP checkpoint {src.description[5:]} does not exist: pass an existing open_clip checkpoint "
            f"file for {src.model_name} ({_option('clip_checkpoint', flags, 'PATH')})."
        )
    hf_hub = src.tag_cfg.get("hf_hub", "")
    if hf_hub:
        repo_id = os.path.split(hf_hub)[0]
        files = " or ".join(_hub_candidates(hf_hub))
        how = (
            f"pre-download it on a machine with network access, e.g. `huggingface-cli download {repo_id} "
            f"{_hub_candidates(hf_hub)[0]}` (or `python -c \"import open_clip; open_clip.create_model("
            f"'{src.model_name}', pretrained='{src.pretrained}')\"`), and copy the hub cache folder to "
            f"{hf_cache_dir()} (or point HF_HUB_CACHE at it); {local}"
        )
        what = f"{files} of hub repo {repo_id}"
    else:
        what = f"{os.path.basename(src.tag_cfg.get('url', ''))} ({src.tag_cfg.get('url', '')})"
        how = f"download it into {CLIP_URL_CACHE.expanduser()}; {local}"
    return (
        f"CLIP weights for open_clip {src.model_name} / {src.pretrained} are not cached ({reason}): missing "
        f"{what}. To fix: {how}."
    )


def resolve_clip_weights(
    model_name: str = "convnext_base_w",
    pretrained: str = "laion2b_s13b_b82k_augreg",
    checkpoint: Optional[Path] = None,
    allow_download: bool = True,
) -> ClipSource:
    """Locate (and if allowed and possible, download) the weights of an open_clip model.

    Args:
        model_name: open_clip model name.
        pretrained: open_clip pretrained tag (ignored when ``checkpoint`` is given).
        checkpoint: a local open_clip checkpoint file, used instead of the tag.
        allow_download: fetch missing weights when the hub is reachable.

    Returns:
        a :class:`ClipSource` whose ``path`` is an existing file.

    Raises:
        WeightsNotFoundError: within seconds when the weights are missing and cannot be fetched.
    """
    src = _clip_lookup(model_name, pretrained, checkpoint)
    if src.path is not None:
        return src
    if checkpoint is not None:
        raise WeightsNotFoundError(_clip_missing_message(src, "no such file"))
    if hub_offline():
        raise WeightsNotFoundError(_clip_missing_message(src, "HF_HUB_OFFLINE is set, nothing is downloaded"))
    if not allow_download:
        raise WeightsNotFoundError(_clip_missing_message(src, "downloads are not allowed here"))
    if not hub_reachable():
        raise WeightsNotFoundError(_clip_missing_message(src, "the hub cannot be reached from this machine"))
    from open_clip.pretrained import download_pretrained

    try:
        path = download_pretrained(src.tag_cfg, cache_dir=None)
    except Exception as err:  # network errors of every kind end here
        raise WeightsNotFoundError(_clip_missing_message(src, f"download failed: {err}")) from err
    return ClipSource(model_name, pretrained, Path(path), src.tag_cfg, src.description)


def _clip_problem(model_name: str, pretrained: str, checkpoint: Optional[Path],
                  flags: Optional[str] = None) -> Optional[str]:
    """Why the CLIP weights cannot be had (None when cached, or downloadable now)."""
    try:
        src = _clip_lookup(model_name, pretrained, checkpoint)
    except WeightsNotFoundError as err:
        return str(err)
    if src.path is not None:
        return None
    if checkpoint is not None:
        return _clip_missing_message(src, "no such file", flags)
    if hub_offline():
        return _clip_missing_message(src, "HF_HUB_OFFLINE is set, nothing is downloaded", flags)
    if not hub_reachable():
        return _clip_missing_message(src, "the hub cannot be reached from this machine", flags)
    return None


def check_weights(config: Any, sam: bool = True, flags: Optional[str] = None) -> None:
    """Check, before any work starts, that every weight file a preprocessing config needs is there.

    Args:
        config: a :class:`~oig_nerfstudio.preprocess.per_image.PreprocessConfig` (read: ``random_weights``,
            ``sam_model_type``, ``sam_checkpoint``, ``clip_model``, ``clip_pretrained``, ``clip_checkpoint``,
            ``compute_local``, ``compute_context``).
        sam: whether SAM is needed (False when the masks are given).
        flags: the command-line prefix of the config's fields (:data:`NS_TRAIN_FLAGS` for ns-train): the
            message then names the options as flags (``--pipeline.datamanager.preprocess.sam-checkpoint``),
            else as the Python field names (``sam_checkpoint=``).

    Raises:
        WeightsNotFoundError: one error listing every missing file and how to provide it. CLIP
            weights not cached but downloadable (hub reachable, not offline) are not an error:
            they are fetched when the model is first built.
    """
    if getattr(config, "random_weights", False):
        return
    problems = []
    if sam:
        problems.append(_sam_problem(config.sam_model_type, config.sam_checkpoint, flags))
    if getattr(config, "compute_local", True) or getattr(config, "compute_context", True):
        problems.append(_clip_problem(config.clip_model, config.clip_pretrained, config.clip_checkpoint, flags))
    problems = [p for p in problems if p]
    if problems:
        raise WeightsNotFoundError(
            f"Pretrained weights are missing (or pass {_option('random_weights', flags, 'True')} for a test run "
            "with random models, whose masks and features mean nothing):\n- " + "\n- ".join(problems)
        )


__all__ = [
    "CLIP_URL_CACHE",
    "ClipSource",
    "NS_TRAIN_FLAGS",
    "DEFAULT_WEIGHTS_DIR",
    "SAM_CHECKPOINTS",
    "SamCheckpoint",
    "WEIGHTS_DIR_ENV",
    "WeightsNotFoundError",
    "check_weights",
    "file_identity",
    "hf_cache_dir",
    "hub_offline",
    "hub_reachable",
    "resolve_clip_weights",
    "resolve_sam_checkpoint",
    "weights_dirs",
]
