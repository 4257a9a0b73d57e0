"""nerfstudio plumbing: the scene reader (:mod:`~oig_nerfstudio.data.dataparser`), the datamanager that
supplies masks and mask embeddings (:mod:`~oig_nerfstudio.data.datamanager`), and the readers of
LangSplat's feature layout (:mod:`~oig_nerfstudio.data.langsplat_io`) and of ground-truth masks
(:mod:`~oig_nerfstudio.data.gt_masks`)."""
