"""ns-train's trainer for openinsgaussian: the inputs are checked before anything is written.

nerfstudio's ``ns-train`` prints the config and writes ``<run>/config.yml`` before it builds the
pipeline, and the pipeline is what reads the data: a wrong ``--data`` would fail only then, as a
traceback, leaving a run folder that holds nothing but its config. Here:

- :class:`OIGTrainerConfig` checks the inputs first (:func:`check_training_inputs`, called from
  ``print_to_terminal``, the first thing ``ns-train`` does with a parsed config): the data folder
  (its layout, that every image named by the poses exists and decodes, their sizes) and, where
  preprocessing needs them, the pretrained weights, named by their ns-train flags. A problem ends
  ``ns-train`` with one message and exit status 1, before any run folder exists.
- :class:`OIGTrainer` turns the same input errors raised later (a config given with
  ``--load-config``, weights needed by a preprocessing that runs in this process) into that one
  message, and removes the run folder when it provably holds nothing but ``config.yml`` and empty
  folders (:func:`remove_untrained_run`).
- A SIGINT or SIGTERM while the masks and features are computed before training ends with one
  line saying what the feature cache kept and how to go on, and exit status 130 / 143.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Tuple, Type

from nerfstudio.engine.trainer import Trainer, TrainerConfig
from nerfstudio.utils.rich_utils import CONSOLE

from oig_nerfstudio.data.datamanager import PreprocessingInterrupted, resolve_mask_source
from oig_nerfstudio.data.dataparser import SceneDataError
from oig_nerfstudio.model.gaussian_io import GaussianFileError
from oig_nerfstudio.preprocess.per_image import needs_sam
from oig_nerfstudio.preprocess.weights import NS_TRAIN_FLAGS, WeightsNotFoundError, check_weights

INPUT_ERRORS: Tuple[Type[BaseException], ...] = (SceneDataError, WeightsNotFoundError, GaussianFileError)
"""Errors a user's input causes (the message says what to do): ns-train ends with the message, no traceback."""


class TrainingInputError(SystemExit):
    """An input problem found before training: the message goes to stderr, the exit status is 1."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def data_folder(config: TrainerConfig) -> Path:
    """The data folder ns-train will read (``--data``, else the datamanager's or the dataparser's)."""
    dm = config.pipeline.datamanager
    data = config.data if config.data is not None else getattr(dm, "data", None)
    return Path(data if data is not None else dm.dataparser.data)


def check_training_inputs(config: TrainerConfig) -> None:
    """Read the scene as training will (both splits), and check the weights a background preprocessing
    needs; raises :class:`TrainingInputError` with the reader's message."""
    dm = config.pipeline.datamanager
    data = data_folder(config)
    parser_config = copy.deepcopy(dm.dataparser)
    parser_config.data = data
    try:
        parser = parser_config.setup()
        for split in ("train", "val"):
            parser.get_dataparser_outputs(split=split)
    except INPUT_ERRORS as err:
        raise TrainingInputError(str(err)) from err
    source = resolve_mask_source(dm.mask_source, data, dm.language_features_dir)
    if source in ("sam", "gt") and getattr(dm, "overlap_preprocessing", False) and config.load_dir is None:
        # the datamanager checks these when training starts (before the background preprocessing); a run that
        # preprocesses in this process checks them at its first image that is not cached yet
        try:
            check_weights(dm.preprocess, sam=needs_sam(dm.preprocess, source == "gt"), flags=NS_TRAIN_FLAGS)
        except WeightsNotFoundError as err:
            raise TrainingInputError(str(err)) from err


def remove_untrained_run(base_dir: Path, output_dir: Optional[Path] = None) -> bool:
    """Remove ``base_dir`` when it holds nothing but ``config.yml`` and empty folders, then its parents that
    became empty, up to ``output_dir`` (kept). Returns whether it was removed."""
    base_dir = Path(base_dir)
    if not base_dir.is_dir():
        return False
    files = [p for p in base_dir.rglob("*") if not p.is_dir()]
    if any(p != base_dir / "config.yml" for p in files):
        return False
    for p in files:
        p.unlink()
    for d in sorted((p for p in base_dir.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True):
        d.rmdir()
    base_dir.rmdir()
    stop = Path(output_dir).resolve() if output_dir is not None else None
    parent = base_dir.parent
    while parent.resolve() != stop and parent != parent.parent and parent.is_dir() and not any(parent.iterdir()):
        parent.rmdir()
        parent = parent.parent
    return True


@dataclass
class OIGTrainerConfig(TrainerConfig):
    """nerfstudio's TrainerConfig whose ns-train checks the inputs before printing or writing the config."""

    _target: Type = field(default_factory=lambda: OIGTrainer)

    def print_to_terminal(self) -> None:
        """The input checks, then nerfstudio's printout (ns-train calls this first, then ``save_config``)."""
        check_training_inputs(self)
        super().print_to_terminal()


class OIGTrainer(Trainer):
    """nerfstudio's Trainer; input errors and interrupts before training end with one message (module docstring)."""

    def setup(self, test_mode="val") -> None:
        try:
            super().setup(test_mode=test_mode)
        except INPUT_ERRORS as err:
            self._forget_run()
            raise TrainingInputError(str(err)) from None
        except PreprocessingInterrupted as stop:
            CONSOLE.print(stop.message(), markup=False, highlight=False, soft_wrap=True)
            self._forget_run()
            raise SystemExit(stop.exit_code) from None

    def _forget_run(self) -> None:
        """Remove the run folder when nothing but its config is in it, saying so."""
        if remove_untrained_run(self.base_dir, Path(self.config.output_dir)):
            CONSOLE.print(f"Nothing was trained: the run folder {self.base_dir} is removed", markup=False,
                          highlight=False, soft_wrap=True)


__all__ = ["INPUT_ERRORS", "OIGTrainer", "OIGTrainerConfig", "TrainingInputError", "check_training_inputs",
           "data_folder", "remove_untrained_run"]
