"""Old import path of :class:`~oig_nerfstudio.preprocess.sam_masks.SamMaskConfig`, kept so that the
``config.yml`` of runs trained before the preprocessing moved to :mod:`oig_nerfstudio.preprocess` still
loads (nerfstudio's YAML names each config class by its module). New code imports from
``oig_nerfstudio.preprocess.sam_masks``."""

from oig_nerfstudio.preprocess.sam_masks import SamMaskConfig

__all__ = ["SamMaskConfig"]
