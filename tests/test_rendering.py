"""Tests of oig_nerfstudio.model.rendering's camera helpers (the rasterizers have their own test files)."""

import copy

import pytest
import torch
from nerfstudio.cameras.cameras import Cameras

from oig_nerfstudio.model.rendering import camera_intrinsics, get_viewmat


@pytest.mark.parametrize("factor", [1, 2, 4, 8])
@pytest.mark.parametrize("size", [(730, 1000), (1080, 1920), (71, 97)])
def test_camera_intrinsics_are_nerfstudios_rescaled_numbers_and_leave_the_camera_alone(factor, size):
    height, width = size
    cam = Cameras(camera_to_worlds=torch.eye(4)[:3][None], fx=811.37, fy=809.91, cx=width / 2 - 0.3,
                  cy=height / 2 + 0.7, width=width, height=height)
    before = copy.deepcopy(cam)
    K, W, H = camera_intrinsics(cam, 1.0 / factor)
    # nerfstudio's way: rescale the camera in place, read, (try to) restore
    ref = copy.deepcopy(cam)
    ref.rescale_output_resolution(1 / factor)
    torch.testing.assert_close(K, ref.get_intrinsics_matrices(), rtol=0, atol=0)
    assert (W, H) == (int(ref.width.item()), int(ref.height.item()))
    for name in ("fx", "fy", "cx", "cy", "width", "height"):
        assert torch.equal(getattr(cam, name), getattr(before, name)), name


def test_restoring_a_rescaled_camera_loses_pixels_which_is_why_the_model_never_rescales():
    cam = Cameras(camera_to_worlds=torch.eye(4)[:3][None], fx=10.0, fy=10.0, cx=5.0, cy=5.0, width=1000, height=730)
    cam.rescale_output_resolution(1 / 4)
    cam.rescale_output_resolution(4)
    assert int(cam.height.item()) == 728  # 730 -> 182 -> 728: a camera reused across steps must not be rescaled


def test_viewmat_inverts_the_camera_pose_with_opencv_axes():
    c2w = torch.eye(4)[:3][None].clone()
    c2w[0, :3, 3] = torch.tensor([1.0, 2.0, 3.0])
    V = get_viewmat(c2w)
    centre = torch.linalg.inv(V)[0, :3, 3]
    torch.testing.assert_close(centre, torch.tensor([1.0, 2.0, 3.0]))
    assert torch.equal(V[0, :3, :3].diag(), torch.tensor([1.0, -1.0, -1.0]))
