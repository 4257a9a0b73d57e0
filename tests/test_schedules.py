"""Tests of oig_nerfstudio.scripts.schedules (the compressed training schedules of the synthetic scenes)."""

from oig_nerfstudio.scripts.schedules import short_schedule


def _value(args, flag):
    return args[args.index(flag) + 1]


def test_short_schedule_scales_the_rank_weight_switch_with_the_instance_stage():
    """The reference switches L_c's late rank weights 5k steps into its 10k-step instance stage: half-way, so a
    compressed instance stage switches at half its length too (the default 5000 would never be reached)."""
    for instance in (200, 20, 7):
        args = short_schedule(instance=instance)
        assert _value(args, "--pipeline.model.contrast-rank-switch-step") == str(instance // 2)
    args = short_schedule(rgb=10, instance=30, coarse=5, fine=8)
    assert [_value(args, f"--pipeline.model.{s}-end-step") for s in ("rgb", "instance", "coarse", "fine")] == \
        ["10", "40", "45", "53"]


def test_synthetic_runs_turn_the_root_gate_off(tmp_path):
    """The root gate's 100 visible Gaussians per root assume scenes of about a million Gaussians: the synthetic
    scenes' runs turn it off (it is a scene setting, not part of the reference binding of ns-eval's keys)."""
    from oig_nerfstudio.model.language import REFERENCE_BINDING
    from oig_nerfstudio.scripts.schedules import synthetic_args

    args = synthetic_args(tmp_path / "scene", tmp_path / "out")
    assert _value(args, "--pipeline.model.association-root-gate") == "False"
    assert "association_root_gate" not in REFERENCE_BINDING and "min_views" not in REFERENCE_BINDING
