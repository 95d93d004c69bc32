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
