import pytest

from unilact.config import CollectConfig, Config, load_config
from unilact.errors import ConfigError


def test_defaults_and_preset_extends():
    cfg = load_config("smoke")
    assert isinstance(cfg, Config)
    assert cfg.collect.tasks == ["reach-v3", "drawer-close-v3"]
    assert cfg.collect.resolution == 64
    assert cfg.collect.camera == "near"  # inherited from cpu via `extends`


def test_overrides_are_typed():
    cfg = load_config(
        "cpu", ["collect.episodes_per_task=7", "collect.action_noise_std=0.1", "collect.tasks=reach,push"]
    )
    assert cfg.collect.episodes_per_task == 7
    assert cfg.collect.action_noise_std == pytest.approx(0.1)
    assert cfg.collect.tasks == ["reach", "push"]
    assert isinstance(load_config("cpu", ["collect.action_noise_std=1"]).collect.action_noise_std, float)
    assert load_config("cpu", ["lam_train.lr=1e-4"]).lam_train.lr == pytest.approx(1e-4)  # YAML 1.1 string
    with pytest.raises(ConfigError, match="lam_train.lr='fast'"):
        load_config("cpu", ["lam_train.lr=fast"])


def test_misspelt_key_names_nearest():
    with pytest.raises(
        ConfigError, match=r"unknown key 'collect.episode_per_task'.*did you mean 'collect.episodes_per_task'"
    ):
        load_config("cpu", ["collect.episode_per_task=3"])
    with pytest.raises(ConfigError, match=r"unknown key 'colect'.*did you mean 'collect'"):
        load_config("cpu", ["colect.seed=3"])


def test_misspelt_key_in_preset_file(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text("collect:\n  resolutoin: 64\n")
    with pytest.raises(ConfigError, match=r"resolutoin.*did you mean 'collect.resolution'"):
        load_config(str(p))


def test_wrong_types_and_ranges():
    with pytest.raises(ConfigError, match="episodes_per_task='many'"):
        load_config("cpu", ["collect.episodes_per_task=many"])
    with pytest.raises(ConfigError, match="episodes_per_task=2.5"):
        load_config("cpu", ["collect.episodes_per_task=2.5"])
    with pytest.raises(ConfigError, match="resolution=8 is outside 16-1024"):
        load_config("cpu", ["collect.resolution=8"])
    with pytest.raises(ConfigError, match="resolution=2048"):
        CollectConfig(resolution=2048)
    with pytest.raises(ConfigError, match="demo_fraction=1.5"):
        load_config("cpu", ["collect.demo_fraction=1.5"])
    with pytest.raises(ConfigError, match="500-step"):
        load_config("cpu", ["collect.max_steps=499"])


def test_bad_override_syntax_and_unknown_preset():
    with pytest.raises(ConfigError, match="section.field=value"):
        load_config("cpu", ["collect.seed"])
    with pytest.raises(ConfigError, match=r"unknown preset 'cpuu'.*did you mean 'cpu'"):
        load_config("cpuu")


def test_the_long_preset_is_the_cpu_preset_at_seven_times_the_samples():
    """configs/cpu_long.yaml changes only the front end's sizes, the batch, the shift, the steps, stage
    3's latent weight (0.1, measured on two latent chains), the pipeline's episodes (docs/policy.md) and
    the study's protocol: the same recipe otherwise, 7x the fine-tuning samples."""
    import dataclasses

    from unilact.pipeline import no_latent_cfg

    cpu, long = load_config("cpu"), load_config("cpu_long")
    changed = {
        f"{section}.{k}"
        for section in (f.name for f in dataclasses.fields(Config) if f.name != "preset")  # a name, not a section
        for k, v in dataclasses.asdict(getattr(long, section)).items()
        if v != dataclasses.asdict(getattr(cpu, section))[k]
    }
    assert changed == {
        "data.augment_shift",
        "policy.conv_channels",
        "policy.keypoints",
        "policy.latent_weight",
        "pretrain.steps",
        "pretrain.batch_size",
        "finetune.steps",
        "finetune.batch_size",
        "eval.pipeline_episodes",
        "study.demo_fraction",
        "study.budgets",
        "study.variants",
        "study.seeds",
        "study.lanes",
    }
    assert (long.study.demo_fraction, long.study.budgets, long.study.seeds) == (0.9, ["all", 10], 2)
    assert (cpu.policy.latent_weight, long.policy.latent_weight) == (1.0, 0.1)
    samples = lambda c: c.finetune.steps * c.finetune.batch_size  # noqa: E731
    assert samples(no_latent_cfg(long)) == 7 * samples(no_latent_cfg(cpu)) == 896_000


def test_the_paper_presets_have_the_papers_head_and_loss():
    """The paper* presets keep the paper's action head (no skip route, queries over everything) and
    its unweighted L_latent + L_action; the cpu presets' deviations never leak into them."""
    import dataclasses

    from unilact.config import policy_head_line

    for name in ("paper", "paper_calvin", "paper_oxe"):
        p = load_config(name).policy
        assert (p.action_skip, p.action_context, p.plan_source) == (False, "all", "labels"), name
        assert (p.latent_weight, p.arm_weight, p.gripper_weight) == (1.0, 1.0, 1.0), name
        assert policy_head_line(dataclasses.asdict(p)).startswith("Policy head: the paper's"), name


def test_plan_source_is_refused_where_no_plan_codes_are_read():
    from unilact.config import PolicyConfig

    assert PolicyConfig(action_skip=True, action_context="codes", plan_source="predicted").plan_source == "predicted"
    for context in ("all", "latents"):
        with pytest.raises(ConfigError, match=rf"policy.plan_source='predicted' .* action_context='{context}'"):
            PolicyConfig(action_skip=True, action_context=context, plan_source="predicted")
    with pytest.raises(ConfigError, match="policy.plan_source"):
        load_config("cpu", ["policy.plan_source=predicted"])
