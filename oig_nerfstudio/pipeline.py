"""The pipeline: nerfstudio's VanillaPipeline, plus the training steps that need both the model and
the data, and the open-vocabulary metrics in ``ns-eval``.

Training callbacks added here (the model's own are in
:meth:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModel.get_training_callbacks`):

- the codebook stages: the coarse and fine k-means fits, with k2 per root from the training masks
  (:mod:`oig_nerfstudio.model.adaptive_k2`);
- the language binding, once, at the schedule's last step (:mod:`oig_nerfstudio.model.language`); in the
  lifting mode (``--pipeline.model.mode lift``), the lifting first (:mod:`oig_nerfstudio.model.lifting`), in
  place of the codebook stages;
- an official run (``--pipeline.model.official-run``, :mod:`oig_nerfstudio.model.official_run`): its Gaussians and
  codebook replace the model's before training, and the run's one step binds language;
- resume: ``--load-dir`` continues to the configured end (``--max-num-iterations`` is the last step
  of the schedule, an absolute step, not a number of further steps);
- interrupts: SIGINT (Ctrl-C) and SIGTERM (``timeout``, Slurm, ``docker stop``) save a checkpoint at
  the current step and exit with a line naming it and the whole command that resumes it (the
  original ``ns-train`` command line with ``--load-dir``); resuming gives the uninterrupted run. An
  interrupt while the instance stage waits for the preprocessing saves the last step's checkpoint
  and says what the feature cache kept.

``ns-eval --load-config .../config.yml`` reports, next to nerfstudio's RGB metrics (PSNR, SSIM,
LPIPS where its weights exist), the LeRF-OVS metrics ``lerf_ovs_miou``, ``lerf_ovs_macc@0.25``,
``lerf_ovs_macc@0.5`` with the per-frame, per-query IoUs (``per_query``), and, where per-point
ground truth exists and Gaussian i is initial point i, the ScanNet point-level ``scannet*_miou`` /
``scannet*_macc``, always from the reference's binding (a model bound with other settings is rebound for
them, its own binding's numbers then under ``*_trained`` keys); both again under ``*_whole`` keys for the
whole-object selection (beyond the reference, see :mod:`oig_nerfstudio.eval.open_vocab`). ``--render-output-path`` also saves predicted and ground-truth masks side by side.
Problems with the labels (malformed files, frames without a camera, categories without a text
embedding) are printed and listed under ``open_vocab_problems``; the rest still evaluates.
"""

from __future__ import annotations

import shlex
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Type, Union

import torch
from nerfstudio.cameras.cameras import Cameras
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackAttributes, TrainingCallbackLocation
from nerfstudio.pipelines.base_pipeline import VanillaPipeline, VanillaPipelineConfig
from nerfstudio.utils import writer
from nerfstudio.utils.rich_utils import CONSOLE
from torch import Tensor

from oig_nerfstudio.data.datamanager import PreprocessingInterrupted
from oig_nerfstudio.eval.open_vocab import (
    OpenVocabEvalConfig,
    evaluate_standard_keys,
    evaluate_whole_objects,
)
from oig_nerfstudio.model.adaptive_k2 import fine_k_per_root
from oig_nerfstudio.model.language import bind_language
from oig_nerfstudio.model.official_run import load_official_run
from oig_nerfstudio.model.lifting import lift_instances

EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}
"""Exit status after an interrupt saved a checkpoint (128 + the signal's number, as shells report it)."""
RESUME_DROPPED_FLAGS = ("--load-dir", "--load-step", "--load-checkpoint", "--load_dir", "--load_step",
                        "--load_checkpoint")
"""Options of the original command line that the resume command replaces by its ``--load-dir``."""


def resume_command(load_dir: Path, argv: Optional[Sequence[str]] = None) -> str:
    """The command that resumes a run: the original ``ns-train`` command line (``sys.argv``) without its own
    ``--load-dir`` / ``--load-step`` / ``--load-checkpoint``, with ``--load-dir load_dir``, quoted for a shell."""
    argv = list(sys.argv if argv is None else argv)
    program = Path(argv[0]).name if argv else "ns-train"
    if program in ("train.py", "__main__.py", ""):
        program = "ns-train"
    args, i = [], 1
    while i < len(argv):
        name = argv[i].split("=", 1)[0]
        if name in RESUME_DROPPED_FLAGS:
            i += 1 if "=" in argv[i] else 2
            continue
        args.append(argv[i])
        i += 1
    return shlex.join([program, *args, "--load-dir", str(load_dir)])


@dataclass
class OIGPipelineConfig(VanillaPipelineConfig):
    """VanillaPipeline whose training binds language and whose eval also reports the open-vocabulary metrics."""

    _target: Type = field(default_factory=lambda: OIGPipeline)
    open_vocab_eval: OpenVocabEvalConfig = field(default_factory=OpenVocabEvalConfig)
    """LeRF-OVS and ScanNet metrics reported by ns-eval."""
    save_on_interrupt: bool = True
    """On SIGINT or SIGTERM during training, save a checkpoint at the current step, then exit."""


class OIGPipeline(VanillaPipeline):
    """VanillaPipeline with the codebook, binding, resume and interrupt callbacks (see module docstring)."""

    config: OIGPipelineConfig

    def __init__(self, config: OIGPipelineConfig, *args, **kwargs):
        super().__init__(config, *args, **kwargs)
        dm = self.datamanager
        self.model.query_controls.set_text_source(
            data_dir=Path(dm.config.dataparser.data), preprocess=getattr(dm.config, "preprocess", None)
        )
        if hasattr(dm, "masked_steps_from"):  # the stages after RGB draw only views with masks (mask_every)
            dm.masked_steps_from = int(self.model.schedule.rgb_end)
        self._trainer = None
        self._final_step: Optional[int] = None
        self._total_steps: Optional[int] = None
        self._pending_signal: Optional[int] = None

    # ------------------------------------------------------------------------------------------
    # training
    # ------------------------------------------------------------------------------------------
    def get_training_callbacks(self, training_callback_attributes: TrainingCallbackAttributes) -> List[TrainingCallback]:
        attrs = training_callback_attributes
        callbacks = super().get_training_callbacks(attrs)
        trainer = attrs.trainer
        official = getattr(self.model.config, "official_run", None)
        if official is not None and trainer is not None and int(trainer._start_step) == 0:
            load_official_run(self.model, Path(official))  # training only: a saved run keeps its own Gaussians
        if attrs.optimizers is not None:
            self._repoint_optimizers(attrs.optimizers)
        if trainer is not None:
            self._trainer = trainer
            self._plan_steps(trainer)
            self._start_preprocessing(int(trainer._start_step))
            if self.config.save_on_interrupt:
                self._install_signal_handlers()
        callbacks += [
            TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], self.codebook_cb),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.final_step_cb),
            TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self.interrupt_cb),
        ]
        return callbacks

    def _repoint_optimizers(self, optimizers) -> None:
        """After a checkpoint load, the per-Gaussian parameters are new tensors (resized to the checkpoint's
        Gaussian count) while the optimisers, built before the load, still hold the old ones: point each
        optimiser at the model's parameter and move its loaded state (Adam moments) along."""
        for name, param in self.model.gauss_params.items():
            opt = optimizers.optimizers.get(name)
            if opt is None:
                continue
            group = opt.param_groups[0]
            old = group["params"][0]
            if old is param:
                continue
            state = opt.state.pop(old, None)
            group["params"] = [param]
            if state:
                opt.state[param] = state

    def _plan_steps(self, trainer) -> None:
        """The last step is ``max_num_iterations - 1`` whether the run starts fresh or resumes: the trainer
        is told to run only the steps that remain (and its progress bar keeps the whole schedule)."""
        total = int(trainer.config.max_num_iterations)
        start = int(trainer._start_step)
        schedule_end = self.model.schedule.total_steps
        if schedule_end == 0 and total > 1:  # nothing to train (an official run): one step, which binds language
            total = trainer.config.max_num_iterations = 1
        elif self.model.config.mode == "lift" and total > max(schedule_end, 1):
            # the lifting trains nothing after the RGB stage (pretrained Gaussians: one step that trains nothing)
            CONSOLE.log(f"Lifting mode: {max(schedule_end, 1)} step(s), the lifting runs after the last; "
                        f"--max-num-iterations {total} is cut to that")
            total = max(schedule_end, 1)
            trainer.config.max_num_iterations = total
        self._total_steps = total
        self._final_step = total - 1
        if start > 0:
            if start >= total:
                CONSOLE.log(
                    f"[yellow]The checkpoint is at step {start - 1}, already at or past the configured end "
                    f"(--max-num-iterations {total}): nothing left to train, the checkpoint is kept as it is. Pass "
                    "a larger --max-num-iterations to train on."
                )
                raise SystemExit(0)  # before nerfstudio's trainer would save a checkpoint of a run of no steps
            CONSOLE.log(f"Resuming at step {start}: {total - start} steps left to step {total - 1}")
            trainer.config.max_num_iterations = total - start
        if total > schedule_end > 0:
            CONSOLE.log(f"[yellow]--max-num-iterations {total} goes past the schedule's end ({schedule_end}): the steps "
                        "after it train nothing; language is bound at the last")
        if total < schedule_end:
            CONSOLE.log(
                f"[yellow]Training stops at step {total}, before the schedule's end ({schedule_end}): "
                "stages after that are cut short"
            )

    def _start_preprocessing(self, start_step: int) -> None:
        """Masks and language features are first needed at the instance stage: when training starts in the RGB
        stage, the datamanager preprocesses in the background meanwhile; otherwise now."""
        dm = self.datamanager
        if not hasattr(dm, "prepare_masks"):
            return
        if self.model.stage_at(start_step) == "rgb" and self.model.schedule.rgb_end > start_step:
            dm.start_background_preprocessing()
        else:
            dm.prepare_masks()

    def codebook_cb(self, step: int) -> None:
        """Before a step: the masks at the first step past the RGB stage (waiting for the background
        preprocessing if it has not finished), and the codebook stages' fits (the model decides when),
        with the adaptive k2."""
        dm = self.datamanager
        if self.model.stage_at(step) != "rgb" and hasattr(dm, "prepare_masks"):
            try:
                dm.prepare_masks()  # at once when the masks are ready
            except PreprocessingInterrupted as stop:
                self._stop_while_preprocessing(step, stop)
            notes = self.model.stats.notes
            if dm.preprocess_wait_seconds is not None and "preprocess_wait_seconds" not in notes:
                notes["preprocess_wait_seconds"] = float(dm.preprocess_wait_seconds)
        if self._trainer is not None and self._total_steps is not None and step == self._trainer._start_step:
            # the progress bar and ETA count absolute steps against the whole schedule
            writer.GLOBAL_BUFFER["max_iter"] = self._total_steps
            self._trainer.config.max_num_iterations = self._total_steps
        self.model.stage_cb(step, fine_k=self.fine_k_per_root, views=self.training_views)

    def training_views(self) -> Tuple[Cameras, List[Tensor]]:
        """The training cameras and their mask maps [H, W] (-1 none), at the training resolution: the codebook
        stages' pseudo ground truth and the reference's adaptive k2 render every training view."""
        dm = self.datamanager
        return dm.train_dataset.cameras, list(getattr(dm, "train_mask_maps", None) or [])

    def fine_k_per_root(self) -> Union[int, Tensor]:
        """k2 per root by the earlier rule (masks under each root's projected centres; ``adaptive_k2_rule
        "centres"``), or the configured k2."""
        model, dm = self.model, self.datamanager
        k2 = model.config.fine_clusters
        maps = getattr(dm, "train_mask_maps", None)
        if not model.config.adaptive_fine_clusters or not maps:
            return k2
        return fine_k_per_root(model.means.detach(), model.codebook, dm.train_dataset.cameras, maps, k2,
                               near_plane=model.scene_near_plane())

    def get_train_loss_dict(self, step: int):
        """nerfstudio's training step; in the lifting mode a step past the RGB stage (pretrained Gaussians:
        the run's one step) trains nothing: a loss without parameters, no render."""
        if self.model.config.mode == "lift" and self.model.stage_at(step) == "done":
            zero = torch.zeros((), device=self.device, requires_grad=True)
            return {}, {"no_training": zero}, {"gaussian_count": self.model.num_points}
        return super().get_train_loss_dict(step)

    def final_step_cb(self, step: int) -> None:
        """At the schedule's last step: the lifting (lifting mode), bind language to the leaves, write the
        stage timings (and the binding's, or the lifting's, wall seconds)."""
        if self._final_step is None or step != self._final_step:
            return
        model = self.model
        model.stats.close_window()  # the last stage's last window, without the binding's time
        model.record_frozen_cache_figures()
        if model.config.mode == "lift":
            self.lift()
        elif model.codebook is None:
            CONSOLE.log("[yellow]Training ended before the codebook stage: no instances, no language binding")
        else:
            t0 = time.perf_counter()
            self.bind_language()
            model.stats.notes["binding_seconds"] = time.perf_counter() - t0
        model.stats.write(model.language_info)

    def lift(self) -> dict:
        """The lifting path's work after the RGB stage (:mod:`oig_nerfstudio.model.lifting`): masks onto the
        Gaussians, instances, the language binding; its wall time (masks ready) goes to ``lift_seconds`` in
        the language summary and stage_stats.json."""
        dm, model = self.datamanager, self.model
        dm.prepare_masks()  # waits for the background preprocessing, if any (not counted)
        if dm.preprocess_wait_seconds is not None:
            model.stats.notes.setdefault("preprocess_wait_seconds", float(dm.preprocess_wait_seconds))
        t0 = time.perf_counter()
        lift_instances(model, dm)
        info = bind_language(model, dm)
        info["lift_seconds"] = time.perf_counter() - t0
        model.stats.notes["lift_seconds"] = info["lift_seconds"]
        CONSOLE.log(f"Lifting and language binding: {info['lift_seconds']:.2f} s after the RGB stage")
        return info

    def bind_language(self, aggregation: Optional[str] = None, fast: bool = True) -> dict:
        """Associate leaves with masks and aggregate their embeddings (:func:`oig_nerfstudio.model.language.bind_language`)."""
        return bind_language(self.model, self.datamanager, aggregation=aggregation, fast=fast)

    def _install_signal_handlers(self) -> None:
        """SIGINT / SIGTERM set a flag; the step in progress finishes, then :meth:`interrupt_cb` saves and exits."""
        if sys.platform == "win32":
            return

        def handler(signum, _frame):
            if self._pending_signal is not None:  # a second Ctrl-C: stop at once
                raise KeyboardInterrupt
            self._pending_signal = signum
            CONSOLE.log(f"[yellow]{signal.Signals(signum).name}: saving a checkpoint after this step")

        try:
            self._default_handlers = {sig: signal.signal(sig, handler) for sig in EXIT_CODES}
        except ValueError:  # not the main thread (e.g. a multi-GPU launch): keep the default behaviour
            pass

    def _restore_signal_handlers(self) -> None:
        """Back to the handlers from before training (e.g. Ctrl-C ends the viewer kept open after training)."""
        for sig, old in getattr(self, "_default_handlers", {}).items():
            signal.signal(sig, old)
        self._default_handlers = {}

    def interrupt_cb(self, step: int) -> None:
        """After a step: if an interrupt arrived, save a checkpoint at this step and exit."""
        if self._pending_signal is None or self._trainer is None:
            if step == self._final_step:
                self._restore_signal_handlers()
            return
        trainer = self._trainer
        trainer.save_checkpoint(step)
        path = trainer.checkpoint_dir / f"step-{step:09d}.ckpt"
        code = EXIT_CODES.get(self._pending_signal, 1)
        CONSOLE.print(f"Interrupted at step {step}: checkpoint saved to {path}; resume with:", markup=False,
                      highlight=False, soft_wrap=True)
        CONSOLE.print(resume_command(trainer.checkpoint_dir), markup=False, highlight=False, soft_wrap=True)
        writer.write_out_storage()
        sys.exit(code)

    def _stop_while_preprocessing(self, step: int, stop: PreprocessingInterrupted) -> None:
        """An interrupt while the instance stage's first step waited for the masks: the steps before it are saved
        (a checkpoint of step - 1, from which a resume starts at this step), then one line, then exit."""
        trainer = self._trainer
        if trainer is None or step == 0:
            raise stop
        trainer.save_checkpoint(step - 1)
        path = trainer.checkpoint_dir / f"step-{step - 1:09d}.ckpt"
        CONSOLE.print(stop.message(f"checkpoint of step {step - 1} saved to {path}; resume with: "
                                   f"{resume_command(trainer.checkpoint_dir)}"),
                      markup=False, highlight=False, soft_wrap=True)
        writer.write_out_storage()
        sys.exit(stop.exit_code)

    # ------------------------------------------------------------------------------------------
    # evaluation
    # ------------------------------------------------------------------------------------------
    def get_average_eval_image_metrics(self, step: Optional[int] = None, output_path: Optional[Path] = None,
                                       get_std: bool = False):
        metrics = {}
        if self.datamanager.eval_dataset is not None and len(self.datamanager.eval_dataset) > 0:
            metrics.update(super().get_average_eval_image_metrics(step, output_path, get_std))
        else:
            CONSOLE.log("[yellow]No eval images in this split: RGB metrics skipped (use a larger scene or eval-mode)")
        metrics.update(self.open_vocab_metrics(output_path))
        return metrics

    def open_vocab_metrics(self, output_path: Optional[Path] = None) -> dict:
        """LeRF-OVS and ScanNet metrics (whichever this scene has ground truth for)."""
        cfg = self.config.open_vocab_eval
        metrics, problems = {}, []
        res = evaluate_standard_keys(self, cfg, output_path)  # the reference's binding, rebound if need be
        metrics.update(res.metrics)
        problems += res.problems
        lerf_done = any(k.startswith("lerf_ovs") for k in metrics)
        scannet_done = any(k.startswith("scannet") for k in metrics)
        if getattr(cfg, "whole_objects", True) and (lerf_done or scannet_done):  # beyond the reference: *_whole keys
            res = evaluate_whole_objects(self, cfg, lerf=lerf_done, scannet=scannet_done)
            metrics.update(res.metrics)
            problems += res.problems
        for p in problems:
            CONSOLE.log(f"[yellow]{p}")
        if problems:
            metrics["open_vocab_problems"] = problems
        return metrics
