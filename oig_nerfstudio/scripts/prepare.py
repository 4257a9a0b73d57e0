"""``oig-prepare``: a folder of your own photos -> a posed COLMAP scene that ``ns-train openinsgaussian`` reads.

    oig-prepare photos/ scene/                              # SIFT, exhaustive matching, incremental SfM
    oig-prepare photos/ scene/ --matcher sequential         # video frames / photos taken in order
    oig-prepare photos/ scene/ --max-image-size 1000 --overwrite

Structure from motion runs in `pycolmap <https://pypi.org/project/pycolmap/>`_ (COLMAP's Python
bindings; the PyPI wheels run on the CPU): SIFT features, exhaustive or sequential matching with
geometric verification, incremental mapping (the largest model is kept), then undistortion to
PINHOLE cameras. The result is the layout LeRF-OVS scenes come in::

    scene/images/       undistorted photos (long side at most --max-image-size)
    scene/sparse/0/     cameras.bin (PINHOLE), images.bin, points3D.bin

Every argument and path is checked before pycolmap is imported, so a typo fails at once.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, List, Literal, Optional, Tuple

import tyro
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, SpinnerColumn, TextColumn, TimeElapsedColumn

from oig_nerfstudio.progress import LoopProgress

CONSOLE = Console(soft_wrap=True)  # long paths and commands stay on one line, copy-pasteable

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
"""Photo file types COLMAP reads (case-insensitive)."""
CONVERTIBLE_SUFFIXES = (".heic", ".heif", ".webp", ".avif", ".dng", ".cr2", ".nef", ".arw")
"""Common photo types COLMAP cannot read; they are named in the error so the user can convert them."""
MIN_REGISTERED = 3
"""Fewest registered images that make a usable scene."""
MIN_IMAGE_SIZE = 100
"""Smallest accepted --max-image-size / --sfm-max-image-size other than 0."""
EXTRACT_CHUNK = 8
"""Images per feature extraction call (the granularity of the progress bar)."""


class PrepareError(ValueError):
    """Bad arguments or paths, or a reconstruction too small to train on; the message says what to do."""


@dataclass
class PrepareCommand:
    """Make a COLMAP scene (images/ + sparse/0, PINHOLE cameras) from a folder of photos with pycolmap."""

    photos: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="PHOTOS_DIR")]]
    """Folder of photos (jpg, png, tif, bmp; only its top level is read)."""
    scene: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="SCENE_DIR")]]
    """Output scene folder: images/ and sparse/0/ are written here."""
    max_image_size: int = 1600
    """Long side in pixels of the undistorted output images, and of the images SIFT sees unless --sfm-max-image-size (0: full size)."""
    sfm_max_image_size: Optional[int] = None
    """Long side in pixels of the images SIFT sees (default: --max-image-size; 0: full size)."""
    matcher: Literal["exhaustive", "sequential"] = "exhaustive"
    """Image pairs to match: every pair (any photo order), or neighbours in file-name order (video frames; much faster)."""
    sequential_overlap: int = 10
    """With --matcher sequential: how many following images each image is matched with."""
    camera_model: Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE", "OPENCV_FISHEYE"] = "SIMPLE_RADIAL"
    """Lens model estimated by SfM (undistortion then makes PINHOLE cameras); OPENCV for wide lenses, OPENCV_FISHEYE for fisheyes."""
    single_camera: bool = True
    """All photos share one camera (same device, same zoom); --no-single-camera estimates one camera per photo."""
    max_num_features: int = 8192
    """Most SIFT features kept per image."""
    num_threads: int = -1
    """CPU threads for pycolmap (-1: all cores)."""
    seed: int = 0
    """Random seed of pycolmap's RANSAC and mapper."""
    overwrite: bool = False
    """Replace an existing scene's images/ and sparse/ (other files in the scene folder are kept)."""
    verbose: bool = False
    """Show COLMAP's own log."""


@dataclass
class PrepareResult:
    """What a preparation produced."""

    scene: Path
    """The scene folder written."""
    num_images: int
    """Photos given to SfM."""
    num_registered: int
    """Photos with a recovered pose (and an undistorted image in scene/images)."""
    num_points: int
    """3D points of the kept model."""
    mean_reprojection_error: float
    """Mean reprojection error of the kept model, in pixels of the photos."""
    num_models: int
    """Models the mapper produced (only the largest is kept)."""
    unregistered: List[str]
    """Photos SfM could not place."""
    seconds: float
    """Wall time of the whole preparation."""


def list_photos(folder: Path) -> Tuple[List[str], List[str]]:
    """Photo names COLMAP can read in ``folder`` (top level, sorted), and names of photos it cannot read."""
    names, unreadable = [], []
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.name.startswith("."):
            continue
        suffix = p.suffix.lower()
        if suffix in IMAGE_SUFFIXES:
            names.append(p.name)
        elif suffix in CONVERTIBLE_SUFFIXES:
            unreadable.append(p.name)
    return names, unreadable


def _nearest_existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _is_within(path: Path, folder: Path) -> bool:
    try:
        path.relative_to(folder)
        return True
    except ValueError:
        return False


def validate(cmd: PrepareCommand) -> List[str]:
    """Check arguments and paths without importing pycolmap; returns the photo names to use.

    Raises:
        PrepareError: with a message saying what to fix.
    """
    photos = Path(cmd.photos).expanduser()
    scene = Path(cmd.scene).expanduser()
    for name, value in (("--max-image-size", cmd.max_image_size), ("--sfm-max-image-size", cmd.sfm_max_image_size)):
        if value is not None and value != 0 and value < MIN_IMAGE_SIZE:
            raise PrepareError(f"{name} {value} is too small: give a long side of at least {MIN_IMAGE_SIZE} pixels, "
                               "or 0 for the photos' own size")
    if cmd.sequential_overlap < 1:
        raise PrepareError(f"--sequential-overlap {cmd.sequential_overlap} must be at least 1")
    if cmd.max_num_features < 100:
        raise PrepareError(f"--max-num-features {cmd.max_num_features} is too few for SfM: give at least 100 "
                           "(the default 8192 suits most photos)")
    if cmd.num_threads == 0 or cmd.num_threads < -1:
        raise PrepareError(f"--num-threads {cmd.num_threads}: give a positive count, or -1 for all cores")
    if not photos.exists():
        raise PrepareError(f"photo folder {photos} does not exist: pass the folder that holds your photos")
    if not photos.is_dir():
        raise PrepareError(f"{photos} is not a folder: pass the folder that holds your photos, not one photo")
    names, unreadable = list_photos(photos)
    if not names:
        hint = ""
        if unreadable:
            hint = (f" It holds {len(unreadable)} photo(s) COLMAP cannot read (e.g. {unreadable[0]}): "
                    "convert them to JPEG first.")
        elif any(p.is_dir() for p in photos.iterdir()):
            hint = " Only its top level is read: point at the sub-folder that holds the photos."
        raise PrepareError(f"no photos ({', '.join(IMAGE_SUFFIXES)}) in {photos}.{hint}")
    if len(names) < MIN_REGISTERED:
        raise PrepareError(f"{photos} holds {len(names)} photo(s): structure from motion needs at least "
                           f"{MIN_REGISTERED} (in practice dozens, each overlapping its neighbours)")
    if scene.exists() and not scene.is_dir():
        raise PrepareError(f"scene path {scene} exists and is not a folder: pass a new or empty folder")
    photos_r, scene_r = photos.resolve(), scene.resolve()
    for sub in ("images", "sparse"):
        if _is_within(photos_r, scene_r / sub):
            raise PrepareError(f"the photos are inside {scene / sub}, which oig-prepare writes: the undistorted "
                               "images would replace them. Pass another scene folder, or move the photos elsewhere")
    if scene.exists() and any(scene.iterdir()):
        if not cmd.overwrite:
            raise PrepareError(f"scene folder {scene} is not empty: pass --overwrite to replace its images/ and "
                               "sparse/, or choose a new folder")
    anchor = _nearest_existing(scene_r)
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise PrepareError(f"cannot write to {anchor}: choose a scene folder where you have write permission")
    _check_photo_sizes(photos, names, cmd.single_camera)
    return names


def _check_photo_sizes(photos: Path, names: List[str], single_camera: bool) -> None:
    """Every photo must open; with one shared camera they must also share one size (COLMAP skips the others)."""
    from PIL import Image, UnidentifiedImageError

    sizes = {}
    for name in names:
        try:
            with Image.open(photos / name) as im:  # reads the header only
                sizes.setdefault(im.size, name)
        except (OSError, UnidentifiedImageError) as err:
            raise PrepareError(f"cannot read photo {photos / name} ({err}): remove or re-export it") from err
        if single_camera and len(sizes) > 1:
            shown = ", ".join(f"{n} is {w}x{h}" for (w, h), n in sizes.items())
            raise PrepareError(f"the photos differ in size ({shown}) but --single-camera is on: pass "
                               "--no-single-camera (one camera per photo), or use photos of one camera and orientation")


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError as err:
        raise PrepareError("oig-prepare needs pycolmap (COLMAP's Python bindings): "
                           "`pip install 'pycolmap>=4.2,<4.3'`, or reinstall with scripts/install.sh") from err
    return pycolmap


def _progress() -> LoopProgress:
    """A rich bar per step on a terminal, plain progress lines in a log."""
    return LoopProgress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), console=CONSOLE)


def _largest_model(models: dict):
    """The reconstruction with the most registered images (None if there is none)."""
    if not models:
        return None
    return max(models.values(), key=lambda rec: (rec.num_reg_images(), rec.num_points3D()))


def prepare(cmd: PrepareCommand) -> PrepareResult:
    """Run SfM on ``cmd.photos`` and write ``cmd.scene/images`` + ``cmd.scene/sparse/0`` (PINHOLE)."""
    names = validate(cmd)
    pycolmap = _import_pycolmap()
    start = time.perf_counter()
    photos = Path(cmd.photos).expanduser().resolve()
    scene = Path(cmd.scene).expanduser().resolve()
    if not cmd.verbose:
        pycolmap.logging.minloglevel = 2  # errors only
    pycolmap.set_random_seed(cmd.seed)
    sfm_size = cmd.max_image_size if cmd.sfm_max_image_size is None else cmd.sfm_max_image_size

    created = not scene.exists()
    scene.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=".oig-prepare-", dir=scene))  # same disk as the scene: moves are renames
    try:
        database = work / "database.db"
        with _progress() as bar:
            # 1. photos and cameras into the database, then SIFT in chunks (one progress step per chunk)
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = cmd.camera_model
            camera_mode = pycolmap.CameraMode.SINGLE if cmd.single_camera else pycolmap.CameraMode.PER_IMAGE
            pycolmap.Database.open(database).close()
            pycolmap.import_images(database, photos, camera_mode=camera_mode, image_names=names, options=reader)
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.max_image_size = sfm_size if sfm_size > 0 else -1
            extraction.num_threads = cmd.num_threads
            extraction.sift.max_num_features = cmd.max_num_features
            task = bar.add_task("SIFT features", total=len(names))
            for i in range(0, len(names), EXTRACT_CHUNK):
                chunk = names[i:i + EXTRACT_CHUNK]
                pycolmap.extract_features(database, photos, image_names=chunk, camera_mode=camera_mode,
                                          reader_options=reader, extraction_options=extraction)
                bar.advance(task, len(chunk))

            # 2. matching + geometric verification
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = cmd.num_threads
            verification = pycolmap.TwoViewGeometryOptions()
            verification.ransac.random_seed = cmd.seed
            task = bar.add_task(f"{cmd.matcher} matching", total=1)
            if cmd.matcher == "exhaustive":
                pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification)
            else:
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = cmd.sequential_overlap
                pairing.num_threads = cmd.num_threads
                pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing,
                                          verification_options=verification)
            bar.advance(task)

            # 3. incremental mapping; one progress step per registered image
            mapping = pycolmap.IncrementalPipelineOptions()
            mapping.num_threads = cmd.num_threads
            mapping.random_seed = cmd.seed
            (work / "sparse").mkdir()
            task = bar.add_task("incremental mapping", total=len(names))
            models = pycolmap.incremental_mapping(
                database, photos, work / "sparse", options=mapping,
                initial_image_pair_callback=lambda: bar.advance(task, 2),
                next_image_callback=lambda: bar.advance(task),
            )
            rec = _largest_model(models)
            num_registered = 0 if rec is None else rec.num_reg_images()
            bar.update(task, completed=num_registered, total=max(num_registered, 1),
                       description=f"incremental mapping: {num_registered} of {len(names)} photos placed")
            if num_registered < MIN_REGISTERED:
                raise PrepareError(
                    f"structure from motion placed {num_registered} of {len(names)} photos (at least "
                    f"{MIN_REGISTERED} are needed). Try: photos with more overlap (each part of the scene in several "
                    "photos, taken while walking around it, not turning on the spot), --matcher sequential for "
                    "photos taken in order, a higher --max-image-size (or --sfm-max-image-size 0), "
                    "--camera-model OPENCV for wide-angle lenses, --no-single-camera for mixed cameras"
                )
            registered = {img.name for img in rec.images.values() if img.has_pose}
            unregistered = [n for n in names if n not in registered]
            num_points = rec.num_points3D()
            reprojection = rec.compute_mean_reprojection_error()
            model_dir = work / "model"
            model_dir.mkdir()
            rec.write(model_dir)

            # 4. undistortion to PINHOLE at the output size
            task = bar.add_task("undistortion", total=1)
            undistort = pycolmap.UndistortCameraOptions()
            undistort.max_image_size = cmd.max_image_size if cmd.max_image_size > 0 else -1
            out = work / "undistorted"
            pycolmap.undistort_images(out, model_dir, photos, output_type="COLMAP", undistort_options=undistort,
                                      num_threads=cmd.num_threads)
            bar.advance(task)
        for sub in ("images", "sparse"):  # an earlier scene is replaced only once the new one exists
            if (scene / sub).exists():
                shutil.rmtree(scene / sub)
        shutil.move(str(out / "images"), str(scene / "images"))
        (scene / "sparse").mkdir()
        shutil.move(str(out / "sparse"), str(scene / "sparse" / "0"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if created and not (scene / "sparse").exists() and not any(scene.iterdir()):
            scene.rmdir()  # a failed run leaves no empty scene folder behind
    return PrepareResult(scene=scene, num_images=len(names), num_registered=num_registered, num_points=num_points,
                         mean_reprojection_error=float(reprojection), num_models=len(models),
                         unregistered=unregistered, seconds=time.perf_counter() - start)


def report(result: PrepareResult, scene_arg: Path) -> None:
    """Print what was made and the commands to run next."""
    r = result
    CONSOLE.print(f"[bold green]scene written to {escape(str(r.scene))}[/]: images/ + sparse/0/ (PINHOLE cameras) "
                  f"in {r.seconds:.0f} s")
    CONSOLE.print(f"  registered images: {r.num_registered} / {r.num_images}   3D points: {r.num_points}   "
                  f"mean reprojection error: {r.mean_reprojection_error:.2f} px (at the photos' resolution)")
    if r.num_models > 1:
        CONSOLE.print(f"  [yellow]SfM made {r.num_models} separate models; the largest is kept[/]")
    if r.unregistered:
        shown = ", ".join(r.unregistered[:8]) + (f" and {len(r.unregistered) - 8} more" if len(r.unregistered) > 8 else "")
        CONSOLE.print(f"  [yellow]not placed (left out of the scene): {escape(shown)}[/]")
    if (r.scene / "transforms.json").exists():
        CONSOLE.print(f"  [yellow]{escape(str(scene_arg))}/transforms.json exists and is read before sparse/0: remove it, or "
                      "train with --pipeline.datamanager.dataparser.data-format colmap[/]")
    CONSOLE.print("next:")
    CONSOLE.print(f"  ns-train openinsgaussian --data {escape(str(scene_arg))}")
    CONSOLE.print("  ns-viewer --load-config outputs/.../config.yml")
    CONSOLE.print('  oig-query --load-config outputs/.../config.yml --text "..." --image-out answer.png', markup=False)


def run(cmd: PrepareCommand) -> PrepareResult:
    """Prepare the scene and print the report; errors end the program with their message."""
    try:
        result = prepare(cmd)
    except PrepareError as err:
        raise SystemExit(f"oig-prepare: {err}") from err
    report(result, cmd.scene)
    return result


def main() -> None:
    run(tyro.cli(PrepareCommand))


if __name__ == "__main__":
    main()
