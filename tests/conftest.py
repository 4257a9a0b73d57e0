"""Shared pytest fixtures and settings for the oig-nerfstudio test suite."""

import os

# No test may reach the network: pretrained weights are never downloaded in tests.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import shutil
import subprocess
import sys
from pathlib import Path

import pytest


def run_cli(args, timeout=1800, check=True):
    """Run a console command of this environment (ns-train, ns-eval, oig-*) and return the result: the one beside
    this Python (a venv), else the one on PATH (a `pip install --target` environment puts them elsewhere)."""
    exe = Path(sys.executable).parent / args[0]
    if not exe.exists() and shutil.which(args[0]):
        exe = Path(shutil.which(args[0]))
    proc = subprocess.run([str(exe), *map(str, args[1:])], capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}")
    return proc


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: small kernels run faster so on two busy shared cores."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def several_torch_threads():
    """torch on at least two threads for one test, for checks of thread-order effects."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(max(2, before))
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory):
    """A SYNTHETIC scene (4 objects on a floor, 24 views at 64x48, stand-in embeddings)."""
    from oig_nerfstudio.synthetic.scene import SyntheticSceneConfig, make_synthetic_scene

    out = tmp_path_factory.mktemp("tiny_scene") / "scene"
    return make_synthetic_scene(SyntheticSceneConfig(output=out, width=64, height=48, num_views=24, num_points=2000,
                                                     progress=False))


@pytest.fixture(scope="session")
def trained_run(tiny_scene, tmp_path_factory):
    """config.yml of one short ns-train run on the synthetic tiny scene (CPU, reference rasterizer)."""
    from oig_nerfstudio.scripts.schedules import synthetic_args

    out = tmp_path_factory.mktemp("tiny_run")
    proc = run_cli(["ns-train", *synthetic_args(tiny_scene, out), "--steps-per-save", "200"])
    config = sorted(out.glob("**/config.yml"))[-1]
    (config.parent / "ns-train.log").write_text(proc.stdout + proc.stderr)  # its output went to a pipe, not a terminal
    return config


@pytest.fixture(scope="session")
def lifted_run(tiny_scene, tmp_path_factory):
    """config.yml of one short lifting run (``--pipeline.model.mode lift``) on the synthetic tiny scene: the RGB
    stage with Gaussian i = seed point i (no densification, frozen centres: the ScanNet point labels apply),
    then the lifting. The codebook schedule's --max-num-iterations is cut to the RGB stage's steps."""
    from oig_nerfstudio.scripts.schedules import synthetic_args

    out = tmp_path_factory.mktemp("tiny_lift")
    run_cli(["ns-train", *synthetic_args(tiny_scene, out), "--pipeline.model.mode", "lift",
             "--pipeline.model.densify", "False", "--pipeline.model.freeze-coordinates", "True"])
    return sorted(out.glob("**/config.yml"))[-1]


@pytest.fixture(scope="session")
def lifted_pipeline(lifted_run):
    """The lifted pipeline loaded through nerfstudio's eval_setup (masks ready)."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(lifted_run, test_mode="val")
    return pipeline


@pytest.fixture(scope="session")
def trained_pipeline(trained_run):
    """The trained pipeline loaded through nerfstudio's eval_setup (masks ready)."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, step = eval_setup(trained_run, test_mode="val")
    return pipeline


@pytest.fixture
def cli():
    """Run a console command of this environment: cli(["ns-train", ...], check=False)."""
    return run_cli


TRAINING_FIXTURES = {"trained_run", "trained_pipeline", "lifted_run", "lifted_pipeline", "fox_scene"}
"""Fixtures that train a model or run structure-from-motion: every test using one is in the slow lane."""


def pytest_collection_modifyitems(config, items):
    """Tests that train (through a fixture or ns-train itself) are marked slow: `-m "not slow"` is the
    quick lane (`./scripts/test.sh --quick`)."""
    for item in items:
        if TRAINING_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
