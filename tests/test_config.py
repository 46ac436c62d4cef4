import pytest

from rrto_slam.config import CONFIG_DIR, load_config
from rrto_slam.errors import InputError


def test_every_preset_loads():
    names = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    assert {"default", "paper-tanks", "paper-co3d", "fast"} <= set(names)
    for name in names:
        load_config(name)


def test_paper_preset_is_the_published_protocol():
    cfg = load_config("paper-tanks")
    assert (cfg.tracking.solver, cfg.tracking.iters, cfg.tracking.lr) == ("adam", 300, 1e-3)
    assert (cfg.local.max_iters, cfg.local.psnr_target, cfg.tracking.lambda_depth) == (1000, 35.0, 0.0)
    assert load_config("paper-co3d").tracking.solver == "adam"  # via base:


def test_overrides_and_types():
    cfg = load_config("default", ["tracking.lambda_depth=0", "mapping.enabled=false", "tracking.pyramid=[2, 1]",
                                  "seed=7"])
    assert cfg.tracking.lambda_depth == 0.0 and isinstance(cfg.tracking.lambda_depth, float)
    assert cfg.mapping.enabled is False and cfg.tracking.pyramid == [2, 1] and cfg.seed == 7


def test_variant_applies_last_and_rrto_graph_is_the_default():
    cfg = load_config("paper-tanks", ["variant=rrto"], variant="photometric")
    assert cfg.variant == "photometric" and cfg.tracking.solver == "adam"
    assert load_config("default").variant == "rrto-graph"
    assert load_config("paper-co3d").window.adam_iters == 100 and load_config("paper-tanks").window.adam_iters == 30


def test_every_design_variant_is_selectable():
    from rrto_slam.variants import VARIANTS

    design = ["photometric", "mp-ungated", "mp-gated", "wj-photo", "wj-uniform", "wj-fb", "full-uniform", "rrto",
              "rrto-graph"]
    # rrto-graph without its feature start, and with loop closure, so compare shows each on and off
    extra = ["rrto-graph-photometric-start", "rrto-graph-loops"]
    assert list(VARIANTS) == design + extra
    for name in design + extra:
        assert load_config("default", variant=name).variant == name
    assert not load_config("default").loops.enabled
    assert load_config("default", variant="rrto-graph-loops").loops.enabled
    with pytest.raises(InputError, match="unknown variant 'nope'; choose one of photometric"):
        load_config("default", variant="nope")


@pytest.mark.parametrize("item, message", [("tracking.nope=1", "unknown configuration key"),
                                           ("mapping.enabled=3", "true or false"), ("seed", "key=value")])
def test_bad_overrides(item, message):
    with pytest.raises(InputError, match=message):
        load_config("default", [item])


def test_unknown_preset_lists_the_known_ones():
    with pytest.raises(InputError, match="presets: .*default"):
        load_config("nonexistent")


def test_exponent_floats_without_a_dot(tmp_path):
    """YAML 1.1 reads 1e9 and 1e-3 as strings; a float setting takes them, from --set and from a preset file."""
    cfg = load_config("default", ["geometric.max_scale_disagreement=1e9", "tracking.lr=1e-3"])
    assert cfg.geometric.max_scale_disagreement == 1e9 and cfg.tracking.lr == 1e-3
    preset = tmp_path / "p.yaml"
    preset.write_text("tracking:\n  lr: 2e-4\n")
    assert load_config(preset).tracking.lr == 2e-4


def test_a_config_from_an_older_checkpoint_gets_the_keys_added_since():
    import pickle

    from rrto_slam.config import FeatureConfig, complete

    cfg = load_config("default", ["tracking.lambda_depth=3"])
    old = pickle.loads(pickle.dumps(cfg))
    del old.__dict__["features"], old.tracking.__dict__["start_search_roll_deg"]  # as saved before they existed
    with pytest.raises(AttributeError):
        _ = old.features
    complete(old)
    assert old.features == FeatureConfig() and old.tracking.start_search_roll_deg == []
    assert old.tracking.lambda_depth == 3 and old == cfg


def test_the_fingerprint_follows_every_setting_but_the_checkpoint_interval():
    base = load_config("default").fingerprint()
    assert load_config("default").fingerprint() == base  # stable across loads
    assert load_config("default", ["checkpoint_every=3"]).fingerprint() == base
    for override in ("seed=1", "tracking.lambda_depth=0", "stride=2"):
        assert load_config("default", [override]).fingerprint() != base, override
    assert load_config("default", variant="photometric").fingerprint() != base


def test_default_v1_keeps_the_settings_it_measures_against():
    v1, now = load_config("default-v1"), load_config("default")
    assert (v1.local.lr_color, v1.local.lr_opacity, v1.local.lr_scale, v1.local.psnr_target) == (0.02, 0.05, 0.01, 40)
    assert (now.local.lr_color, now.local.lr_opacity, now.local.lr_scale, now.local.psnr_target) == (0.04, 0.1, 0.02,
                                                                                                     40.5)
    assert (v1.compiled_kernels, v1.tracking.tol_px, v1.tracking.depth_edge) == (False, 0.0, 0.0)
    assert now.compiled_kernels and (now.tracking.tol_px, now.tracking.depth_edge) == (0.05, 0.05)
    assert (v1.tracking.step_stretch, v1.window.hold_converged) == (1.0, False)
    assert (now.tracking.step_stretch, now.window.hold_converged) == (2.0, True)
    assert (v1.graph.settle_px, now.graph.settle_px) == (None, 0.2)
    assert (v1.reliability.backward_tol_px, now.reliability.backward_tol_px) == (None, 0.2)


def test_a_run_recorded_with_a_key_since_removed_still_reads():
    """A run.json from before COLMAP's front end left the bundle stage names ``bundle.features`` and
    ``bundle.colmap_start_below``: read back, they are dropped (resume, refine and view still open the run); a key
    that never existed is still refused."""
    from rrto_slam.config import Config, config_from_dict
    from rrto_slam.errors import InputError

    old = Config().to_dict()
    old["bundle"] = {**old["bundle"], "features": "colmap", "colmap_start_below": 0.85}
    assert config_from_dict(old).bundle == Config().bundle
    old["bundle"]["no_such_key"] = 1
    with pytest.raises(InputError, match="no_such_key"):
        config_from_dict(old)
