"""Small helpers shared by the tests (importable: pytest puts tests/ on sys.path)."""

import numpy as np
import torch


def eval_psnr(pipeline) -> float:
    """Mean PSNR of a pipeline's model over its eval images."""
    model = pipeline.model
    was_training = model.training
    model.eval()
    vals = []
    for cam, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
        with torch.no_grad():
            out = model.get_outputs_for_camera(cam)
        vals.append(model.get_image_metrics_and_images(out, batch)[0]["psnr"])
    model.train(was_training)
    return float(np.mean(vals))
