"""Run nerfstudio's stock ``splatfacto`` (``ns-train splatfacto ...``) on a machine without network.

Stock splatfacto builds an LPIPS metric at construction, which downloads AlexNet weights; with no
network that fails. This wrapper replaces only that metric by a stub (LPIPS is then reported as 0)
and runs the unmodified training entry point, as the speed baseline of docs/benchmarks.md.

    python benchmarks/stock_splatfacto.py --data SCENE --max-num-iterations 3000 ... colmap --colmap-path sparse/0
"""

import torch
import torchmetrics.image.lpip as lpip


class _NoLPIPS(torch.nn.Module):
    def __init__(self, *args, **kwargs):
        super().__init__()

    def forward(self, *args, **kwargs):
        return torch.tensor(0.0)


lpip.LearnedPerceptualImagePatchSimilarity = _NoLPIPS

if __name__ == "__main__":
    import sys

    from nerfstudio.scripts.train import entrypoint

    sys.argv = ["ns-train", "splatfacto", *sys.argv[1:]]
    entrypoint()
