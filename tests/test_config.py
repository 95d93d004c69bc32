"""Config: recipes, --set overrides with type coercion, unknown keys, TOML round trip."""

from __future__ import annotations

import pytest
import tomllib

from sgtool.config import SlamConfig, apply_override, dump_toml, load_config, recipe_names
from sgtool.errors import ConfigError


def test_recipes_exist_and_load():
    assert {"synthetic", "tum", "replica", "scannet"} <= set(recipe_names())
    for name in recipe_names():
        cfg = load_config(name)
        assert cfg.data.downscale > 0
    assert load_config("synthetic").data.downscale == 0.5
    assert load_config("tum").semantics.source == "none"


def test_overrides_coerce_types():
    cfg = load_config(
        "synthetic",
        [
            "tracking.iterations=7",
            "mapping.lr_means=1e-3",
            "densify.enabled=false",
            "ba.terms=rgb,depth",
            "render.backend=dense",
            "data.downscale=1",
        ],
    )
    assert cfg.tracking.iterations == 7 and isinstance(cfg.tracking.iterations, int)
    assert cfg.mapping.lr_means == pytest.approx(1e-3)
    assert cfg.densify.enabled is False
    assert cfg.ba.terms == ["rgb", "depth"]
    assert cfg.render.backend == "dense"
    assert cfg.data.downscale == 1.0 and isinstance(cfg.data.downscale, float)
    apply_override(cfg, 'ba.terms=["sem"]')
    assert cfg.ba.terms == ["sem"]


def test_unknown_key_names_close_match():
    with pytest.raises(
        ConfigError, match=r"tracking\.iteratons.*did you mean tracking\.iterations"
    ):
        load_config(None, ["tracking.iteratons=3"])
    with pytest.raises(ConfigError, match=r"unknown key 'trackin'.*tracking"):
        load_config(None, ["trackin.iterations=3"])


def test_bad_values_and_recipes(tmp_path):
    with pytest.raises(ConfigError, match="not a valid int"):
        load_config(None, ["tracking.iterations=abc"])
    with pytest.raises(ConfigError, match="not a valid int"):
        load_config(None, ["tracking.iterations=2.5"])
    with pytest.raises(ConfigError, match="not key=value"):
        load_config(None, ["tracking.iterations"])
    with pytest.raises(ConfigError, match="is a section"):
        load_config(None, ["tracking=3"])
    with pytest.raises(ConfigError, match="did you mean synthetic"):
        load_config("synthetc")
    with pytest.raises(ConfigError, match="render.backend must be one of"):
        load_config(None, ["render.backend=fast"])
    with pytest.raises(ConfigError, match="tracking.no_velocity_passes must be >= 1"):
        load_config(None, ["tracking.no_velocity_passes=0"])
    with pytest.raises(ConfigError, match=r"mapping.keyframe_iterations must be >= 0 \(or -1"):
        load_config(None, ["mapping.keyframe_iterations=-2"])
    mc = load_config(None, ["mapping.iterations=6", "mapping.keyframe_iterations=0"]).mapping
    assert (mc.iterations_for(True), mc.iterations_for(False)) == (0, 6)
    assert load_config(None, ["mapping.iterations=6"]).mapping.iterations_for(True) == 6
    bad = tmp_path / "bad.toml"
    bad.write_text("[mapping]\nitterations = 3\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*mapping\.itterations.*mapping\.iterations"):
        load_config(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("[mapping\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_recipe_then_override_precedence(tmp_path):
    r = tmp_path / "r.toml"
    r.write_text("seed = 3\n[tracking]\niterations = 11\n")
    cfg = load_config(r, ["tracking.iterations=12"])
    assert cfg.seed == 3 and cfg.tracking.iterations == 12
    assert cfg.mapping.iterations == SlamConfig().mapping.iterations


def test_toml_round_trip():
    cfg = load_config("synthetic", ["ba.terms=sem", "eval.holdout_every=4"])
    text = cfg.to_toml()
    back = SlamConfig.from_dict(tomllib.loads(text))
    assert back == cfg
    assert tomllib.loads(dump_toml({"a": 1, "t": {"x": [1.5, 2.0], "s": 'q"'}})) == {
        "a": 1,
        "t": {"x": [1.5, 2.0], "s": 'q"'},
    }


def test_removed_keys_are_errors_in_recipes_but_dropped_from_stored_configs(tmp_path):
    from sgtool.config import REMOVED_KEYS

    assert set(REMOVED_KEYS) == {"tracking.first_iterations", "prune.min_age"}
    with pytest.raises(ConfigError, match=r"--set: key 'prune.min_age' was removed .*delete it"):
        load_config("synthetic", ["prune.min_age=2"])
    bad = tmp_path / "old.toml"
    bad.write_text("[tracking]\nfirst_iterations = 10\n")
    with pytest.raises(ConfigError, match=r"old\.toml: key 'tracking\.first_iterations' was rem"):
        load_config(bad)
    # a checkpoint's config written before the removal still resumes, unchanged otherwise
    stored = SlamConfig().to_dict()
    stored["tracking"]["first_iterations"] = 0
    stored["prune"]["min_age"] = 0
    stored["tracking"]["iterations"] = 9
    cfg = SlamConfig.from_dict(stored)
    assert cfg.tracking.iterations == 9
    assert cfg.to_dict() == SlamConfig.from_dict(cfg.to_dict()).to_dict()
    assert "min_age" not in cfg.to_dict()["prune"]


def test_choice_fields_are_literals_checked_by_validate():
    import typing

    from sgtool.config import BackendName, BAConfig, validate
    from sgtool.render import BACKENDS

    assert typing.get_args(BackendName) == BACKENDS
    assert BACKENDS == ("auto", "reference", "native", "gsplat", "dense")
    hints = typing.get_type_hints(BAConfig)
    assert typing.get_args(hints["selection"]) == ("covisible", "recent")
    for key, value, msg in [
        ("tracking.odometry", "always", "tracking.odometry must be off, previous, model or both"),
        ("tracking.odometry_method", "icp", "hybrid, point_to_plane or intensity"),
        ("semantics.source", "labels", "semantics.source must be gt, none or net"),
        ("ba.selection", "newest", "ba.selection = 'newest'; use covisible or recent"),
        ("ba.terms", "sem,colour", r"ba.terms has unknown entries \['colour'\]"),
    ]:
        with pytest.raises(ConfigError, match=msg):
            load_config("synthetic", [f"{key}={value}"])
    cfg = load_config("synthetic", ["ba.terms=depth", "tracking.odometry=off"])
    validate(cfg)
    assert cfg.ba.terms == ["depth"] and cfg.tracking.odometry == "off"


def test_densify_and_prune_strategies_and_learning_rates_come_from_the_config():
    from sgtool.map.densify import DensifyStrategy
    from sgtool.map.prune import PruneStrategy

    cfg = load_config("synthetic", ["densify.init_opacity=0.7", "prune.min_opacity=0.02"])
    d, p = cfg.densify.strategy(), cfg.prune.strategy()
    assert d == DensifyStrategy(0.5, 50.0, 1, 0.7, 0.8)
    assert p == PruneStrategy(min_opacity=0.02, max_radius_fraction=0.1)
    # one set of defaults, the values runs used before (the strategies' own were 0.5 and 1.0)
    assert SlamConfig().densify.strategy() == DensifyStrategy()
    assert (DensifyStrategy().init_opacity, DensifyStrategy().radius_factor) == (0.99, 0.8)
    assert SlamConfig().prune.strategy() == PruneStrategy() == PruneStrategy(0.005, 0.1)
    lrs = cfg.mapping.param_lrs()
    assert list(lrs) == ["means", "log_radii", "rgb", "opacity_logits", "embeddings"]
    assert lrs["means"] == 0.0005 and lrs["opacity_logits"] == cfg.mapping.lr_opacity == 0.05
