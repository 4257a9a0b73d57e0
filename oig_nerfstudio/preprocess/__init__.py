"""Per-image preprocessing before training (docs/method.md, "Preprocessing"): SAM automatic masks at
LangSplat's levels (:mod:`~oig_nerfstudio.preprocess.sam_masks`, with its decoder and mask NMS), local
and context CLIP features per mask (:mod:`~oig_nerfstudio.preprocess.clip_features`), the weight files
they need (:mod:`~oig_nerfstudio.preprocess.weights`) and the on-disk feature cache
(:mod:`~oig_nerfstudio.preprocess.feature_cache`). :func:`oig_nerfstudio.preprocess.run.preprocess_images`
is the entry point: it computes each image with :mod:`~oig_nerfstudio.preprocess.per_image`, in this
process or sharded over several GPUs (:mod:`~oig_nerfstudio.preprocess.sharded`).
"""
