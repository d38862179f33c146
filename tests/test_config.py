"""Config loading and validation: defaults, messages naming the dotted key, matrices, hashes."""

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from soc_cli.config import Config, config_from_dict, load_config, resolve_matrix, section_hash
from soc_cli.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _yaml(tmp_path, text, name="cfg.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _error(data):
    with pytest.raises(ConfigError) as info:
        config_from_dict(data)
    return str(info.value)


# --- defaults and shipped configs ---------------------------------------------------------


def test_defaults_are_the_documented_ones():
    cfg = config_from_dict({})
    assert cfg == Config() == config_from_dict(None)
    assert cfg.model.name == "heat1d" and cfg.model.factory is None and cfg.model.params == {}
    assert cfg.horizon.steps == 250
    assert (cfg.noise.process_cov, cfg.noise.measurement_cov, cfg.noise.initial_cov) == (1.0, 1.0, 0.0)
    o = cfg.optimize
    assert (o.max_iter, o.ensemble_size, o.seed) == (100, 50, 0)
    i = cfg.identify
    assert (i.impulse, i.p, i.q, i.order, i.rank_tol) == (0.01, 15, 15, "auto", 1.0e-8)
    d = cfg.design
    assert (d.output_weight, d.control_weight, d.terminal_weight, d.initial_cov) == (None, None, None, 0.0)
    e = cfg.evaluate
    assert (e.runs, e.seed, e.controllers) == (1000, 1, ["closed_loop", "open_loop"])
    assert (cfg.executor.kind, cfg.executor.address) == ("local", None)


def test_a_config_of_empty_sections_is_the_default(tmp_path):
    path = _yaml(tmp_path, "model: {}\nhorizon: {}\ncost: {}\nidentify: {}\n")
    assert load_config(path) == Config()


def test_shipped_configs_load():
    paper = load_config(CONFIGS / "heat1d_paper.yaml")
    assert paper.model.name == "heat1d" and paper.horizon.steps == 250
    assert paper.noise.initial_cov == 1.0 and paper.evaluate.runs == 1000
    assert paper.evaluate.controllers == ["closed_loop", "mpc", "open_loop", "oracle"]
    smoke = load_config(CONFIGS / "heat1d_smoke.yaml")
    assert smoke.model.params == {"n": 20} and smoke.horizon.steps == 40
    assert (smoke.identify.p, smoke.identify.q) == (6, 6) and smoke.cost.hold_start == 6.0


def test_resolved_yaml_round_trips():
    cfg = load_config(CONFIGS / "heat1d_smoke.yaml")
    assert config_from_dict(yaml.safe_load(cfg.to_yaml())) == cfg


# --- error messages -----------------------------------------------------------------------


def test_unknown_top_level_key_with_hint():
    msg = _error({"modle": {"name": "heat1d"}})
    assert "modle: unknown key" in msg and "did you mean 'model'" in msg


def test_unknown_nested_key_with_hint():
    msg = _error({"identify": {"pp": 3}})
    assert "identify.pp: unknown key" in msg and "did you mean 'p'" in msg
    msg = _error({"evaluate": {"run": 3}})
    assert "evaluate.run: unknown key" in msg and "did you mean 'runs'" in msg


@pytest.mark.parametrize("section, key", [("optimize", "alpha"), ("identify", "floor"), ("cost", "weight_x")])
def test_unknown_keys_are_named(section, key):
    assert f"{section}.{key}: unknown key" in _error({section: {key: 1}})


@pytest.mark.parametrize("section, key", [("optimize", "interpolation"), ("cost", "integral_weight"),
                                          ("identify", "float_tol"), ("evaluate", "str")])
def test_unknown_keys_that_look_like_type_names_are_named(section, key):
    assert f"{section}.{key}: unknown key" in _error({section: {key: 1}})


def test_wrong_type_names_the_key():
    msg = _error({"identify": {"p": "x"}})
    assert msg.startswith("config: identify.p:") and "'x'" in msg


def test_negative_value_names_key_and_value(tmp_path):
    path = _yaml(tmp_path, "identify:\n  p: -3\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg and "identify.p" in msg and "-3" in msg


@pytest.mark.parametrize(
    "text, key",
    [
        ("identify:\n  impulse: .nan\n", "identify.impulse"),
        ("identify:\n  impulse: .inf\n", "identify.impulse"),
        ("noise:\n  process_cov: -.inf\n", "noise.process_cov"),
        ("noise:\n  measurement_cov: [1.0, .nan]\n", "noise.measurement_cov"),
        ("design:\n  initial_cov: .nan\n", "design.initial_cov"),
        ("optimize:\n  fd_step: .inf\n", "optimize.fd_step"),
    ],
)
def test_non_finite_values_are_rejected(tmp_path, text, key):
    with pytest.raises(ConfigError, match=rf"{key}\b"):
        load_config(_yaml(tmp_path, text))


@pytest.mark.parametrize("key", ["p", "q"])
def test_bool_where_int_expected(tmp_path, key):
    with pytest.raises(ConfigError, match=rf"identify\.{key}: .*True"):
        load_config(_yaml(tmp_path, f"identify:\n  {key}: true\n"))
    with pytest.raises(ConfigError, match=r"horizon\.steps"):
        config_from_dict({"horizon": {"steps": False}})


def test_order_message_names_both_choices():
    msg = _error({"identify": {"order": "Auto"}})
    assert "identify.order" in msg and "'auto'" in msg


def test_unknown_method():
    msg = _error({"optimize": {"method": "newton"}})
    assert "optimize.method" in msg and "'newton'" in msg and "gd" in msg and "lbfgsb" in msg


def test_unknown_controller_and_duplicates():
    assert "evaluate.controllers" in _error({"evaluate": {"controllers": ["closed_loop", "lqr_magic"]}})
    assert "evaluate.controllers" in _error({"evaluate": {"controllers": ["oracle", "oracle"]}})
    assert "evaluate.controllers" in _error({"evaluate": {"controllers": []}})


def test_model_name_and_factory_together():
    assert "model" in _error({"model": {"name": "heat1d", "factory": "pkg.mod:fn"}})
    assert "model" in _error({"model": {"factory": "no_colon"}})


def test_empty_file(tmp_path):
    path = _yaml(tmp_path, "# nothing here\n")
    with pytest.raises(ConfigError, match="empty"):
        load_config(path)


def test_not_yaml(tmp_path):
    path = _yaml(tmp_path, "model: [unclosed\nhorizon: {steps: 3}\n")
    with pytest.raises(ConfigError, match=r"not valid YAML"):
        load_config(path)


def test_not_text(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_bytes(b"\xff\xfe\x00\x81model")
    with pytest.raises(ConfigError, match=str(path)):
        load_config(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match=r"nope\.yaml.*not found"):
        load_config(tmp_path / "nope.yaml")


def test_top_level_list(tmp_path):
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config(_yaml(tmp_path, "- model\n- horizon\n"))
    with pytest.raises(ConfigError, match="top level"):
        config_from_dict("horizon")


def test_section_that_is_not_a_mapping():
    assert "identify" in _error({"identify": 3})


# --- resolve_matrix -----------------------------------------------------------------------


def test_resolve_matrix_scalar_list_full():
    np.testing.assert_array_equal(resolve_matrix(2.5, 3, "k"), 2.5 * np.eye(3))
    np.testing.assert_array_equal(resolve_matrix([1.0, 2.0, 0.0], 3, "k"), np.diag([1.0, 2.0, 0.0]))
    full = [[2.0, 0.5], [0.5, 1.0]]
    np.testing.assert_array_equal(resolve_matrix(full, 2, "k", definite="pd"), np.array(full))
    np.testing.assert_array_equal(resolve_matrix(0.0, 2, "k"), np.zeros((2, 2)))  # PSD is enough


@pytest.mark.parametrize(
    "spec, definite, match",
    [
        ([1.0, 2.0], "psd", r"noise\.process_cov: .*list of 2"),
        ([[1.0, 0.0], [0.0, 1.0]], "psd", r"noise\.process_cov: .*shape \(2, 2\)"),
        ([[[1.0]]], "psd", r"noise\.process_cov: .*shape"),
        ([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "psd", r"noise\.process_cov: .*symmetric"),
        ([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "psd", r"noise\.process_cov: .*semi-definite"),
        (-1.0, "psd", r"noise\.process_cov: .*semi-definite"),
        ([1.0, -0.1, 1.0], "psd", r"noise\.process_cov: .*semi-definite"),
        ([1.0, 0.0, 1.0], "pd", r"noise\.process_cov: .*positive definite"),
    ],
)
def test_resolve_matrix_errors(spec, definite, match):
    with pytest.raises(ConfigError, match=match):
        resolve_matrix(spec, 3, "noise.process_cov", definite=definite)


def test_ragged_matrix_is_a_config_error():
    cfg = config_from_dict({"noise": {"process_cov": [[1.0, 0.0], [0.0]]}})
    with pytest.raises(ConfigError, match=r"noise\.process_cov"):
        resolve_matrix(cfg.noise.process_cov, 2, "noise.process_cov")


# --- section hashes -----------------------------------------------------------------------

# What each stage reads from the config itself (the rest reaches it through upstream artifacts).
FEEDS = {
    "optimize": {"model", "horizon", "noise", "cost", "optimize"},
    "identify": {"model", "horizon", "identify"},
    "design": {"noise", "design"},
    "evaluate": {"noise", "cost", "design", "evaluate"},
}
CHANGES = {
    "model": {"params": {"n": 20}},
    "horizon": {"steps": 10},
    "noise": {"process_cov": 2.0},
    "cost": {"target": 140.0},
    "optimize": {"seed": 3},
    "identify": {"p": 5},
    "design": {"control_weight": [1.0, 2.0]},
    "evaluate": {"runs": 10},
    "executor": {"kind": "dask", "address": "tcp://127.0.0.1:8786", "chunk": 100},
}


@pytest.mark.parametrize("section", sorted(CHANGES))
def test_section_hash_changes_iff_a_feeding_section_changes(section):
    base = Config()
    changed = config_from_dict({section: CHANGES[section]})
    for stage, feeds in FEEDS.items():
        differs = section_hash(changed, stage) != section_hash(base, stage)
        assert differs == (section in feeds), (stage, section)


def test_section_hash_ignores_spelled_out_defaults_and_key_order():
    explicit = config_from_dict({
        "identify": {"q": 15, "p": 15, "order": "auto"},
        "model": {"name": "heat1d", "params": {}},
        "evaluate": {"seed": 1, "runs": 1000},
    })
    for stage in FEEDS:
        assert section_hash(explicit, stage) == section_hash(Config(), stage)
    a = config_from_dict({"model": {"params": {"n": 20, "dt": 0.5}}})
    b = config_from_dict({"model": {"params": {"dt": 0.5, "n": 20}}})
    assert section_hash(a, "identify") == section_hash(b, "identify")
    h = section_hash(a, "identify")
    assert len(h) == 64 and int(h, 16) >= 0


# --- properties ---------------------------------------------------------------------------

POS_INT = st.integers(1, 10**9)
VALID = {
    "p": POS_INT,
    "q": POS_INT,
    "impulse": st.floats(min_value=0.0, exclude_min=True, allow_nan=False, allow_infinity=False),
    "order": st.one_of(POS_INT, st.just("auto")),
}
NOT_NUMBERS = st.one_of(st.text(max_size=8), st.none(), st.booleans(), st.lists(st.integers(), max_size=2),
                        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))
NON_INTEGRAL = st.floats(allow_nan=True, allow_infinity=True).filter(lambda f: not float(f).is_integer())
INVALID = {
    "p": st.one_of(st.integers(max_value=0), NON_INTEGRAL, NOT_NUMBERS),
    "q": st.one_of(st.integers(max_value=0), NON_INTEGRAL, NOT_NUMBERS),
    "impulse": st.one_of(st.floats(max_value=0.0), st.integers(max_value=0),
                         st.sampled_from([math.nan, math.inf, -math.inf]), NOT_NUMBERS),
    "order": st.one_of(st.integers(max_value=0), NON_INTEGRAL,
                       NOT_NUMBERS.filter(lambda v: v != "auto")),
}


@given(st.fixed_dictionaries({}, optional=VALID))
@settings(max_examples=150, deadline=None)
def test_valid_identify_values_round_trip(values):
    cfg = config_from_dict({"identify": values})
    for key, value in values.items():
        assert getattr(cfg.identify, key) == value
    assert config_from_dict(cfg.model_dump(mode="json")) == cfg
    assert config_from_dict(yaml.safe_load(cfg.to_yaml())) == cfg


@given(st.sampled_from(sorted(INVALID)).flatmap(lambda k: st.tuples(st.just(k), INVALID[k])))
@settings(max_examples=300, deadline=None)
def test_invalid_identify_values_always_raise_config_error(case):
    key, value = case
    with pytest.raises(ConfigError) as info:
        config_from_dict({"identify": {key: value}})
    assert f"identify.{key}" in str(info.value)


# --- with_overrides and None ---------------------------------------------------------------


NULLABLE_SET = {  # a config that sets each nullable key to a value
    "identify": {"max_markov_error": 0.2, "performance_outputs": {"kind": "pod", "modes": 3}, "max_lag": 7,
                 "batch_size": 4},
    "optimize": {"knot_spacing": 5, "batch_size": 8},
    "cost": {"band": 2.0, "u_lower": -1.0},
    "evaluate": {"batch_size": 16},
    "design": {"output_weight": 0.2},   # null: from the task
}


@pytest.mark.parametrize("key", [f"{s}.{k}" for s, keys in NULLABLE_SET.items() for k in keys])
def test_an_override_of_none_sets_null_as_yaml_does(tmp_path, key):
    cfg = config_from_dict(NULLABLE_SET)
    section, name = key.split(".")
    nulled = cfg.with_overrides({key: None})
    assert getattr(getattr(nulled, section), name) is None
    assert nulled.overrides == {key: None}
    # the truth: the same config with `key: null` written in the file
    data = {s: dict(keys) for s, keys in NULLABLE_SET.items()}
    data[section][name] = None
    assert f"{name}: null" in yaml.safe_dump(data)
    assert load_config(_yaml(tmp_path, yaml.safe_dump(data))) == nulled
    # keyword form alike; None was ignored before (the key kept its value)
    assert cfg.with_overrides(**{key.replace(".", "__"): None}) == nulled != cfg


def test_an_override_of_none_for_the_cost_keeps_band_none_not_the_models_default():
    from soc_cli.models import build_model
    from soc_cli.stages.problem import cost_settings

    model = build_model({"name": "heat1d", "params": {"n": 10}})
    assert cost_settings(Config(), model)["band"] == 3.0            # heat1d's own band
    assert cost_settings(Config().with_overrides({"cost.band": None}), model)["band"] is None


@pytest.mark.parametrize("key", ["evaluate.runs", "optimize.seed", "identify.order", "design.initial_cov",
                                 "cost.target", "cost.hold_weight", "horizon.steps", "evaluate.figures"])
def test_an_override_of_none_is_refused_where_null_is_no_value(key):
    with pytest.raises(ConfigError) as info:
        Config().with_overrides({key: None})
    assert str(info.value) == (f"override {key!r}: None (null) is not a value this key takes; "
                               f"give a value, or leave {key!r} out to keep the config's")


def test_an_override_of_none_for_an_unknown_key_names_the_key():
    with pytest.raises(ConfigError, match=r"evaluate\.nope: unknown key"):
        Config().with_overrides({"evaluate.nope": None})
