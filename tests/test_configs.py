"""Method registration and configuration: the methods listed by ns-train, the ScanNet and lifting ones derived
from the LeRF one,
every new config field documented (its docstring becomes its --help), registration cheap."""

import dataclasses
import subprocess
import sys

import pytest
import torch


def _new_fields(cls, base):
    base_names = {f.name for f in dataclasses.fields(base)} if base else set()
    return [f for f in dataclasses.fields(cls) if f.name not in base_names and not f.name.startswith("_")]


CONFIGS = [
    ("oig_nerfstudio.model.openinsgaussian", "OpenInsGaussianModelConfig", "nerfstudio.models.splatfacto", "SplatfactoModelConfig"),
    ("oig_nerfstudio.data.datamanager", "OIGDataManagerConfig", "nerfstudio.data.datamanagers.full_images_datamanager", "FullImageDatamanagerConfig"),
    ("oig_nerfstudio.data.dataparser", "OIGDataParserConfig", "nerfstudio.data.dataparsers.nerfstudio_dataparser", "NerfstudioDataParserConfig"),
    ("oig_nerfstudio.pipeline", "OIGPipelineConfig", "nerfstudio.pipelines.base_pipeline", "VanillaPipelineConfig"),
    ("oig_nerfstudio.eval.open_vocab", "OpenVocabEvalConfig", None, None),
    ("oig_nerfstudio.preprocess.per_image", "PreprocessConfig", None, None),
    ("oig_nerfstudio.preprocess.sam_masks", "SamMaskConfig", None, None),
    ("oig_nerfstudio.synthetic.config", "SyntheticSceneConfig", None, None),
    ("oig_nerfstudio.scripts.query", "QueryCommand", None, None),
    ("oig_nerfstudio.scripts.export", "ExportCommand", None, None),
    ("oig_nerfstudio.scripts.ablate", "AblateCommand", None, None),
    ("oig_nerfstudio.scripts.demo", "DemoCommand", None, None),
    ("oig_nerfstudio.scripts.reproduce", "LerfOvsCommand", None, None),
    ("oig_nerfstudio.scripts.reproduce", "ScanNetCommand", None, None),
]


@pytest.mark.parametrize("module,name,base_module,base_name", CONFIGS)
def test_every_new_config_field_has_a_docstring(module, name, base_module, base_name):
    import importlib

    from tyro._docstrings import get_field_docstring

    cls = getattr(importlib.import_module(module), name)
    base = getattr(importlib.import_module(base_module), base_name) if base_module else None
    missing = [f.name for f in _new_fields(cls, base) if not (get_field_docstring(cls, f.name, ()) or "").strip()]
    assert not missing, f"{name}: fields without a docstring: {missing}"


def test_both_methods_are_registered_and_scannet_is_derived():
    from nerfstudio.plugins.registry import discover_methods

    methods, _ = discover_methods()
    assert {"openinsgaussian", "openinsgaussian-scannet"} <= set(methods)
    lerf, scannet = methods["openinsgaussian"], methods["openinsgaussian-scannet"]
    ml, ms = lerf.pipeline.model, scannet.pipeline.model
    assert ml.densify and not ml.freeze_coordinates
    assert (ml.rgb_end_step, ml.instance_end_step, ml.coarse_end_step, ml.fine_end_step) == (30000, 40000, 50000, 70000)
    assert not ms.densify and ms.freeze_coordinates
    assert (ms.rgb_end_step, ms.instance_end_step, ms.coarse_end_step, ms.fine_end_step) == (30000, 50000, 70000, 90000)
    assert scannet.pipeline.datamanager.camera_res_scale_factor == 0.5
    assert lerf.max_num_iterations == 70000 and scannet.max_num_iterations == 90000


def test_lift_method_is_the_lerf_setting_in_the_lifting_mode():
    """openinsgaussian-lift: the LeRF setting with model.mode "lift" and only the RGB stage's steps; the
    codebook method's mode stays "codebook" (neither path's defaults change)."""
    from oig_nerfstudio.configs import lerf_config, lift_config, openinsgaussian_lift

    lift, lerf = openinsgaussian_lift.config, lerf_config()
    assert lift.method_name == "openinsgaussian-lift" and lift.pipeline.model.mode == "lift"
    assert lerf.pipeline.model.mode == "codebook"
    assert lift.max_num_iterations == lift.pipeline.model.rgb_end_step == 30000
    lift.pipeline.model.mode = "codebook"
    for f in dataclasses.fields(lerf.pipeline.model):  # every other model setting is LeRF's
        assert getattr(lift.pipeline.model, f.name) == getattr(lerf.pipeline.model, f.name), f.name
    assert lift_config(lerf).pipeline.datamanager.mask_level == lerf.pipeline.datamanager.mask_level


def test_fast_method_is_the_lerf_setting_on_a_shorter_schedule():
    """openinsgaussian-fast: the LeRF setting with only the schedule's fields and mask_every changed; its stages keep their
    order, densification and the L_c rank switch end inside their stages, every root of the fine stage gets
    its turn, the means' decay ends with the RGB stage; the codebook method's schedule stays the reference's."""
    from oig_nerfstudio.configs import FAST_INSTANCE_LR, FAST_MASK_EVERY, FAST_SCHEDULE, lerf_config, openinsgaussian_fast

    fast, lerf = openinsgaussian_fast.config, lerf_config()
    m = fast.pipeline.model
    assert fast.method_name == "openinsgaussian-fast" and m.mode == "codebook"
    assert 0 < m.rgb_end_step < m.instance_end_step < m.coarse_end_step < m.fine_end_step == fast.max_num_iterations
    assert fast.max_num_iterations <= lerf.max_num_iterations / 4
    assert m.warmup_length < m.stop_split_at < m.rgb_end_step
    assert 0 < m.contrast_rank_switch_step < m.instance_end_step - m.rgb_end_step
    assert m.coarse_clusters * m.fine_root_every <= m.fine_end_step - m.coarse_end_step
    assert fast.optimizers["means"]["scheduler"].max_steps == m.rgb_end_step
    assert fast.optimizers["ins_feat"]["optimizer"].lr == FAST_INSTANCE_LR
    assert lerf.optimizers["ins_feat"]["optimizer"].lr == 0.001 and lerf.max_num_iterations == 70000
    for f in dataclasses.fields(lerf.pipeline.model):  # every other model setting is LeRF's
        if f.name not in FAST_SCHEDULE:
            assert getattr(m, f.name) == getattr(lerf.pipeline.model, f.name), f.name
    for name in ("features_dc", "opacities", "scales", "quats"):
        assert fast.optimizers[name]["optimizer"].lr == lerf.optimizers[name]["optimizer"].lr
    # masks on every second view; every other datamanager setting is LeRF's (the default: every view)
    assert fast.pipeline.datamanager.mask_every == FAST_MASK_EVERY == 2 and lerf.pipeline.datamanager.mask_every == 1
    for f in dataclasses.fields(lerf.pipeline.datamanager):
        if f.name != "mask_every":
            assert getattr(fast.pipeline.datamanager, f.name) == getattr(lerf.pipeline.datamanager, f.name), f.name


def test_scannet_config_has_the_scannet_preset_values():
    """The ScanNet method sets the model fields of the official train_scannet.sh itself (k2 5, pos_weight 1.0,
    occurrence threshold 2), the same values as the 'scannet' scene preset; LeRF's are the figurines preset's."""
    from oig_nerfstudio.configs import lerf_config, scannet_config
    from oig_nerfstudio.model.openinsgaussian_config import SCENE_PRESETS

    scannet = scannet_config(lerf_config()).pipeline.model
    lerf = lerf_config().pipeline.model
    for key, value in SCENE_PRESETS["scannet"].items():
        assert getattr(scannet, key) == value, key
    for key, value in SCENE_PRESETS["figurines"].items():
        assert getattr(lerf, key) == value, key
    assert lerf.scene_preset == scannet.scene_preset == "none"
    assert lerf.stop_split_at == 15000


def test_registration_imports_no_heavy_optional_package():
    # (cv2 is fine: nerfstudio's own datamanager imports it)
    code = ("import sys, oig_nerfstudio.configs; "
            "bad = [m for m in ('segment_anything', 'open_clip', 'timm', 'open3d') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow
def test_ns_train_help_lists_both_methods(cli):
    proc = cli(["ns-train", "--help"], timeout=300)
    assert "openinsgaussian" in proc.stdout and "openinsgaussian-scannet" in proc.stdout


def test_checkpoints_hold_no_numpy_scalars():
    """torch >= 2.6 loads checkpoints with weights_only: learning rates must be Python floats."""
    import torch

    from oig_nerfstudio.configs import ExponentialDecaySchedulerConfig

    opt = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    sched = ExponentialDecaySchedulerConfig(lr_final=1e-5, max_steps=100, warmup_steps=10).setup().get_scheduler(opt, 1e-3)
    for _ in range(20):
        opt.step()
        sched.step()
    assert type(opt.param_groups[0]["lr"]) is float
    assert all(type(x) is float for x in sched.state_dict()["_last_lr"])


@pytest.mark.slow
def test_run_ns_train_reports_a_failed_run_and_a_run_without_config(tmp_path, capsys):
    """The demo's and the benchmarks' ns-train wrapper: a failing run exits naming the exit code and
    keeps the whole output in the log; a run that writes no config.yml is an error, not an IndexError."""
    from oig_nerfstudio.scripts.schedules import run_ns_train

    log = tmp_path / "train.log"
    with pytest.raises(SystemExit, match=r"ns-train failed \(exit [1-9]") as err:
        run_ns_train(["openinsgaussian", "--no-such-option"], tmp_path / "runs", log=log)
    assert str(log) in str(err.value)
    assert "no-such-option" in log.read_text()
    assert "no-such-option" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="wrote no config.yml"):
        run_ns_train(["--help"], tmp_path / "runs")


@pytest.mark.parametrize("device", [
    "cpu",
    pytest.param("cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA")]),
])
def test_adam_is_fused_on_cuda_only_and_updates_as_torchs_adam(device):
    from oig_nerfstudio.configs import FusedAdamOptimizerConfig

    gen = torch.Generator().manual_seed(0)
    start = torch.randn(100, 3, generator=gen).to(device)
    grads = [torch.randn(100, 3, generator=gen).to(device) for _ in range(5)]
    ours = torch.nn.Parameter(start.clone())
    ref = torch.nn.Parameter(start.clone())
    opt = FusedAdamOptimizerConfig(lr=0.01, eps=1e-15).setup([ours])
    ref_opt = torch.optim.Adam([ref], lr=0.01, eps=1e-15, foreach=False)
    assert bool(opt.defaults.get("fused")) == (device == "cuda")
    for g in grads:
        ours.grad, ref.grad = g.clone(), g.clone()
        opt.step()
        ref_opt.step()
    torch.testing.assert_close(ours.detach(), ref.detach(), rtol=1e-5, atol=1e-6)
    assert FusedAdamOptimizerConfig(lr=0.01, fused=False).setup([ours]).defaults.get("fused") in (None, False)
