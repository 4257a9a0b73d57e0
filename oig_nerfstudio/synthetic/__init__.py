"""Synthetic scenes: tools for demos and tests with known ground truth, not the model's data path.

:mod:`~oig_nerfstudio.synthetic.scene` writes a scene in the layouts the real pipeline reads (the
``oig-synthetic`` command), :mod:`~oig_nerfstudio.synthetic.render` is its analytic ray caster, and
:mod:`~oig_nerfstudio.synthetic.ground_truth` brings a scene's known instances to a trained model's
Gaussians. Numbers computed with them describe synthetic data, not results on real scenes.
"""
