"""What an OpenInsGaussian checkpoint holds besides the Gaussians, and the checks when one is loaded.

:class:`CheckpointState` is the part of :class:`~oig_nerfstudio.model.openinsgaussian.OpenInsGaussianModel`
that writes and reads the model's derived state through PyTorch's ``get_extra_state`` / ``set_extra_state``:
the codebook, the frozen stage-1 features, the codebook stages' pseudo ground truth and the adaptive k2's
roots per view, the language binding (leaf embeddings, views, validity, mask votes, its summary), a lifted
run's matched masks and summary, the stage timings, and what a resumed run needs to continue exactly as the
uninterrupted one (the densification's accumulators, the random generators). :meth:`CheckpointState.load_state_dict` refuses a checkpoint holding
NaN or infinite Gaussians, codebook or language state (a diverged training), naming the parameter and the
row, and resizes the per-Gaussian parameters to the checkpoint's number of Gaussians.
"""

from __future__ import annotations

import random
from typing import Dict

import numpy as np
import torch
from torch import Tensor
from torch.nn import Parameter

from oig_nerfstudio.model.codebook import TwoLevelCodebook

EXTRA_STATE_VERSION = 1
"""Version of the checkpoint's extra state; a checkpoint of another version is refused."""


class CheckpointState:
    """The checkpoint's extra state and the load-time checks, mixed into the OpenInsGaussian model."""

    def get_extra_state(self) -> Dict:
        state: Dict = {"version": EXTRA_STATE_VERSION}
        if self.codebook is not None:
            state["codebook"] = {k: v.detach().cpu() for k, v in self.codebook.state_dict().items()}
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid", "gaussian_mask_votes",
                     "lift_matches"):
            value = getattr(self, name, None)
            if value is not None:
                state[name] = value.detach().cpu()
        state["language_info"] = dict(self.language_info)
        state["lift_info"] = dict(getattr(self, "lift_info", {}))
        state["last_fit_step"] = dict(self._last_fit_step)
        if self.pseudo_gt_tables is not None:
            state["pseudo_gt"] = {"stage": self.pseudo_gt_stage, "tables": [t.detach().cpu() for t in self.pseudo_gt_tables],
                                  "keep": [k.detach().cpu() for k in self.pseudo_gt_keep]}
        if self.root_occurs is not None:
            state["root_occurs"] = self.root_occurs.detach().cpu()
        self.stats.close_window()  # a checkpoint holds every step timed so far
        state["stage_stats"] = {k: dict(v) for k, v in self.stats.stages.items()}
        state["stage_notes"] = dict(self.stats.notes)
        # what a resumed run needs to continue exactly as the uninterrupted one: the densification's
        # accumulators and the random generators (densification samples, random backgrounds)
        state["strategy_state"] = {k: v.detach().cpu() if isinstance(v, Tensor) else v
                                   for k, v in self.strategy_state.items()}
        np_name, np_keys, np_pos, np_gauss, np_cached = np.random.get_state()
        state["rng"] = {"torch": torch.get_rng_state(), "python": random.getstate(),  # plain types: weights_only loads
                        "numpy": [np_name, torch.from_numpy(np_keys.astype(np.int64)), int(np_pos), int(np_gauss),
                                  float(np_cached)]}
        if torch.cuda.is_available():
            state["rng"]["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def set_extra_state(self, state: Dict) -> None:
        if not isinstance(state, dict) or state.get("version") != EXTRA_STATE_VERSION:
            raise ValueError("checkpoint extra state of an unknown version: was it written by another oig-nerfstudio?")
        device = self.device
        self.codebook = None
        if "codebook" in state:
            self.codebook = TwoLevelCodebook.from_state_dict(state["codebook"]).to(device)
        for name in ("pgt_features", "leaf_embeddings", "leaf_num_views", "leaf_valid", "gaussian_mask_votes",
                     "lift_matches"):
            value = state.get(name)
            setattr(self, name, None if value is None else value.to(device))
        self.language_info = dict(state.get("language_info", {}))
        self.lift_info = dict(state.get("lift_info", {}))
        self._last_fit_step = dict(state.get("last_fit_step", {}))
        pgt = state.get("pseudo_gt")
        self.pseudo_gt_tables = None if pgt is None else [t.to(device) for t in pgt["tables"]]
        self.pseudo_gt_keep = None if pgt is None else [k.to(device) for k in pgt["keep"]]
        self.pseudo_gt_stage = None if pgt is None else pgt["stage"]
        occurs = state.get("root_occurs")
        self.root_occurs = None if occurs is None else occurs.to(device)
        self.stats.stages = {k: dict(v) for k, v in state.get("stage_stats", {}).items()}
        self.stats.notes = dict(state.get("stage_notes", {}))
        if "strategy_state" in state:
            self.strategy_state = {k: v.to(device) if isinstance(v, Tensor) else v
                                   for k, v in state["strategy_state"].items()}
        rng = state.get("rng")
        if rng is not None:
            torch.set_rng_state(rng["torch"])
            random.setstate(rng["python"])
            name, keys, pos, has_gauss, cached = rng["numpy"]
            np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
            if "cuda" in rng and torch.cuda.is_available() and len(rng["cuda"]) == torch.cuda.device_count():
                torch.cuda.set_rng_state_all(rng["cuda"])

    def load_state_dict(self, dict, **kwargs):  # type: ignore[override]
        # refuse NaN / infinite Gaussians and language state (a diverged training), naming the parameter
        extra = dict.get("_extra_state")
        extra = extra if hasattr(extra, "get") else {}
        named = [(k, v) for k, v in dict.items() if k.startswith("gauss_params.")]
        named += [(k, extra.get(k)) for k in ("pgt_features", "leaf_embeddings")]
        named += [(f"codebook.{k}", v) for k, v in (extra.get("codebook") or {}).items()]
        for key, value in named:
            if not isinstance(value, Tensor) or not torch.is_floating_point(value) or value.numel() == 0:
                continue
            bad = ~torch.isfinite(value.reshape(value.shape[0] if value.dim() else 1, -1)).all(dim=1)
            valid = extra.get("leaf_valid")
            if key == "leaf_embeddings" and isinstance(valid, Tensor) and valid.shape == bad.shape:
                bad &= valid.bool()  # unbound leaves hold no embedding to use
            if bool(bad.any()):
                raise ValueError(
                    f"the checkpoint's {key} holds NaN or infinite values (row {int(bad.nonzero()[0])}, "
                    f"{int(bad.sum())} of {bad.numel()} rows): the training diverged; load an earlier checkpoint "
                    "(move the later step-*.ckpt out of the run's nerfstudio_models/) or retrain"
                )
        # resize the per-Gaussian parameters to the checkpoint's number of Gaussians
        newp = dict["gauss_params.means"].shape[0]
        for name, param in self.gauss_params.items():
            shape = (newp,) + tuple(dict[f"gauss_params.{name}"].shape[1:]) if f"gauss_params.{name}" in dict else (
                (newp,) + param.shape[1:]
            )
            self.gauss_params[name] = Parameter(torch.zeros(shape, device=self.device))
        return torch.nn.Module.load_state_dict(self, dict, **kwargs)
