"""The one YAML parser (soc_cli.yamlio): YAML 1.2 core schema, merge keys, bounds, duplicates.

The truth is the YAML 1.2.2 specification (https://yaml.org/spec/1.2.2/): its examples are
quoted with their number and the values the spec gives for them; the merge-key examples are
those of https://yaml.org/type/merge.html. The config-level behaviour is tested through the CLI.
"""

from __future__ import annotations

import math
import time

import h5py
import pytest
import yaml

from soc_cli.config import config_from_dict, load_config
from soc_cli.errors import ArtifactError, ConfigError
from soc_cli.yamlio import MAX_DEPTH, MAX_NODES, dump_yaml, load_yaml_text
from tests.clirun import invoke, stderr_of
from tests.tiny import tiny_config


def load(text):
    return load_yaml_text(text, "t.yaml")


def refused(text, error=ConfigError):
    with pytest.raises(error) as info:
        load_yaml_text(text, "t.yaml", error)
    message = str(info.value)
    assert "\n" not in message and message.startswith("t.yaml: ")
    return message


# --- the specification's examples ----------------------------------------------------------


def test_spec_example_10_9_core_tag_resolution():
    data = load(
        "A null: null\n"
        "Also a null: # Empty\n"
        'Not a null: ""\n'
        "Booleans: [ true, True, false, FALSE ]\n"
        "Integers: [ 0, 0o7, 0x3A, -19 ]\n"
        "Floats: [ 0., -0.0, .5, +12e03, -2E+05 ]\n"
        "Also floats: [ .inf, -.Inf, +.INF, .NAN ]\n"
    )
    assert data["A null"] is None and data["Also a null"] is None and data["Not a null"] == ""
    assert data["Booleans"] == [True, True, False, False]
    assert data["Integers"] == [0, 7, 58, -19] and all(type(v) is int for v in data["Integers"])
    floats = data["Floats"]
    assert floats == [0.0, -0.0, 0.5, 12000.0, -200000.0] and all(type(v) is float for v in floats)
    assert math.copysign(1.0, floats[1]) == -1.0
    inf, minus_inf, plus_inf, nan = data["Also floats"]
    assert inf == plus_inf == math.inf and minus_inf == -math.inf and math.isnan(nan)


def test_spec_example_10_8_json_schema_values_read_alike():
    # Example 10.8 (JSON schema tag resolution) uses only forms the core schema reads the same.
    data = load("A null: null\nBooleans: [ true, false ]\nIntegers: [ 0, -0, 3, -19 ]\n"
                "Floats: [ 0., -0.0, 12e03, -2E+05 ]\nInvalid: [ True, Null, 0o7, 0x3A, +12.3 ]\n")
    assert data["Integers"] == [0, 0, 3, -19]
    assert data["Floats"] == [0.0, -0.0, 12000.0, -200000.0]
    # what the JSON schema refuses, the core schema reads as these
    assert data["Invalid"] == [True, None, 7, 58, 12.3]


def test_spec_example_2_10_and_7_1_anchors_and_aliases():
    data = load("---\nhr:\n  - Mark McGwire\n  # Following node labeled SS\n  - &SS Sammy Sosa\n"
                "rbi:\n  - *SS # Subsequent occurrence\n  - Ken Griffey\n")
    assert data == {"hr": ["Mark McGwire", "Sammy Sosa"], "rbi": ["Sammy Sosa", "Ken Griffey"]}
    # Example 7.1: an anchor defined again; an alias names the latest one
    data = load("First occurrence: &anchor Foo\nSecond occurrence: *anchor\n"
                "Override anchor: &anchor Bar\nReuse anchor: *anchor\n")
    assert data == {"First occurrence": "Foo", "Second occurrence": "Foo",
                    "Override anchor": "Bar", "Reuse anchor": "Bar"}


def test_spec_example_2_19_and_2_20_numbers():
    # 2.19 Integers (the 1.2.2 spec's octal is 0o14) and 2.20 Floating Point
    assert load("canonical: 12345\ndecimal: +12345\noctal: 0o14\nhexadecimal: 0xC\n") == {
        "canonical": 12345, "decimal": 12345, "octal": 12, "hexadecimal": 12}
    data = load("canonical: 1.23015e+3\nexponential: 12.3015e+02\nfixed: 1230.15\n"
                "negative infinity: -.inf\nnot a number: .nan\n")
    assert data["canonical"] == data["exponential"] == data["fixed"] == 1230.15
    assert data["negative infinity"] == -math.inf and math.isnan(data["not a number"])


def test_spec_example_2_21_miscellaneous():
    assert load("null:\nbooleans: [ true, false ]\nstring: '012345'\n") == {
        None: None, "booleans": [True, False], "string": "012345"}


def test_what_the_issue_names():
    data = load("a: [1e-7, 1.0e-3, .5, -1e3, 0200, 010, 0o17, 0x1F]")["a"]
    assert data == [1e-7, 1e-3, 0.5, -1000.0, 200, 10, 15, 31]
    assert [type(v) for v in data] == [float] * 4 + [int] * 4


def test_yaml_1_1_only_forms_are_text():
    # YAML 1.1 read these as 4660, 5, 90 and a date; YAML 1.2's core schema as text.
    assert load("[1_234, 0b101, 1:30, 2024-01-01, -0x1F, 0o8, y, n]") == [
        "1_234", "0b101", "1:30", "2024-01-01", "-0x1F", "0o8", "y", "n"]


def test_explicit_tags():
    assert load("[!!int '0200', !!int 0o17, !!float '1', !!str 12, !!bool 'true', !!null '']") == [
        200, 15, 1.0, "12", True, None]
    assert "'1.5' is not an integer" in refused("x: !!int 1.5")
    assert "'on' is not a boolean; write true or false" in refused("x: !!bool 'on'")


# --- the one departure: YAML 1.1's other booleans ------------------------------------------


@pytest.mark.parametrize("word", ["yes", "No", "ON", "off"])
def test_yaml_1_1_booleans_unquoted_are_refused(word):
    message = refused(f"figures: true\nflag: {word}\n")
    assert message == (f"t.yaml: line 2: {word!r} is text in YAML 1.2, not a boolean; write true or false "
                       f"(or quote it, '{word}', for the text)")
    assert load(f"flag: '{word}'") == {"flag": word} == load(f'flag: "{word}"')


# --- merge keys (https://yaml.org/type/merge.html) -----------------------------------------


MERGE_EXAMPLE = """\
- &CENTER { x: 1, y: 2 }
- &LEFT { x: 0, y: 2 }
- &BIG { r: 10 }
- &SMALL { r: 1 }

# All the following maps are equal:

- # Explicit keys
  x: 1
  y: 2
  r: 10
  label: center/big

- # Merge one map
  << : *CENTER
  r: 10
  label: center/big

- # Merge multiple maps
  << : [ *CENTER, *BIG ]
  label: center/big

- # Override
  << : [ *BIG, *LEFT, *SMALL ]
  x: 1
  label: center/big
"""


def test_merge_keys_as_the_type_page_gives_them():
    maps = load(MERGE_EXAMPLE)[4:]
    assert maps[0] == {"x": 1, "y": 2, "r": 10, "label": "center/big"}
    assert all(m == maps[0] for m in maps[1:])


def test_merge_through_a_mapping_that_merges_and_quoted_merge_is_a_key():
    data = load("base: &b {x: 1, y: 1}\nmid: &m {<<: *b, y: 2}\ntop: {<<: *m, z: 3}\nagain: *m\n")
    assert data["top"] == {"x": 1, "y": 2, "z": 3} and data["again"] == {"x": 1, "y": 2}
    assert load("'<<': 1") == {"<<": 1}
    assert "merging" in refused("a: {<<: 3}")


# --- refusals: one line naming where ------------------------------------------------------


def test_duplicate_keys_are_refused_with_their_line():
    assert refused("a: 1\nb: 2\na: 3\n") == "t.yaml: line 3: key 'a' is given twice"
    assert refused("a: {x: 1, x: 2}") == "t.yaml: line 1: key 'x' is given twice"
    # the same number written two ways is the same key
    assert refused("{1: a, 0o1: b}") == "t.yaml: line 1: key 1 is given twice"
    # a merged key that the mapping sets again is an override, not a duplicate
    assert load("b: &b {x: 1}\nc: {<<: *b, x: 2}") == {"b": {"x": 1}, "c": {"x": 2}}


def test_nesting_is_bounded():
    ok = "[" * (MAX_DEPTH - 1) + "1" + "]" * (MAX_DEPTH - 1)
    assert load(ok) is not None
    deep = "[" * MAX_DEPTH + "1" + "]" * MAX_DEPTH
    assert refused(deep) == f"t.yaml: line 1: nested deeper than {MAX_DEPTH} levels"
    block = "".join("  " * i + f"k{i}:\n" for i in range(5000)) + "  " * 5000 + "v\n"
    assert "nested deeper than 64 levels" in refused(block)
    # aliases cannot stack depth past the bound either
    layers = "a0: &a0 [1]\n" + "".join(f"a{i}: &a{i} [[[[[[[[*a{i - 1}]]]]]]]]\n" for i in range(1, 10))
    assert "nested deeper than 64 levels (aliases expanded)" in refused(layers)


def billion_laughs(levels: int = 9) -> str:
    text = 'lol0: &lol0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    for i in range(1, levels):
        text += f"lol{i}: &lol{i} [" + ", ".join([f"*lol{i - 1}"] * 9) + "]\n"
    return text


def test_a_yaml_bomb_is_refused_fast():
    t0 = time.perf_counter()
    message = refused(billion_laughs())
    seconds = time.perf_counter() - t0
    assert "expands to more than 250,000 nodes" in message and "YAML bomb" in message
    assert message.startswith("t.yaml: line 6: ")   # lol5 is 597,871 nodes: refused on the line that crosses
    assert seconds < 5   # generous; it takes about a millisecond (a bound, not a benchmark)


def test_aliases_within_the_bound_are_read_and_counted_expanded(monkeypatch):
    small = load(billion_laughs(4))        # 9**4 = 6561 leaves
    assert len(small["lol3"]) == 9 and small["lol3"][0][0][0] == ["lol"] * 9
    assert MAX_NODES == 250_000
    # {a: &a [0 x 9], b: [*a x m]}: 1 + (1 + 10) + (1 + 1 + 10 m) nodes, the aliases expanded
    monkeypatch.setattr("soc_cli.yamlio.MAX_NODES", 54)
    text = "a: &a [0, 0, 0, 0, 0, 0, 0, 0, 0]\nb: [{}]\n"
    assert load(text.format(", ".join(["*a"] * 4)))["b"][3] == [0] * 9        # 54 nodes
    assert "expands to more than 54 nodes" in refused(text.format(", ".join(["*a"] * 4) + ", 1"))


def test_a_recursive_alias_is_refused():
    assert refused("a: &a [1, *a]") == ("t.yaml: line 1: alias *a is inside the node it names "
                                         "(a recursive structure); a config is a tree")
    assert "alias *m is inside" in refused("m: &m {x: *m}")


def test_not_yaml_names_line_and_cause():
    assert refused("a: [1, 2\nb: 3\n").startswith("t.yaml: not valid YAML at line ")
    assert refused("a: 1\n---\nb: 2\n") == ("t.yaml: not valid YAML at line 2 (expected a single document in the "
                                            "stream, but found another document)")
    assert "found undefined alias 'nope'" in refused("a: *nope")


def test_the_error_class_is_the_callers():
    assert refused("a: 1\na: 1", ArtifactError) == "t.yaml: line 2: key 'a' is given twice"


# --- writing: what is written reads back ---------------------------------------------------


def test_dump_quotes_text_that_yaml_1_2_reads_as_numbers():
    data = {"s": ["1e-7", "0o17", "1e3", ".5", "yes", "off", "0200", "x", "1_000"],
            "n": [1e-7, 200, -1e3, None, True, math.inf], "nested": {"a": [1, {"b": "-1e3"}]}}
    text = dump_yaml(data)
    assert load(text) == data
    # what no reader could misread stays as PyYAML writes it
    assert dump_yaml({"a": [1.0e-7, 200, "x", None]}) == yaml.safe_dump({"a": [1.0e-7, 200, "x", None]},
                                                                       sort_keys=False)


def test_a_config_round_trips_through_its_stored_yaml():
    cfg = config_from_dict({"model": {"command": ["./sim", "1e3", "yes", "0o17"]}, "optimize": {"fd_step": 1e-7}})
    assert cfg.model.command == ["./sim", "1e3", "yes", "0o17"]
    assert config_from_dict(load(cfg.to_yaml())) == cfg


# --- through the CLI ------------------------------------------------------------------------


def _tiny_text() -> str:
    return yaml.safe_dump(tiny_config(), sort_keys=False)


def one_line_exit_2(tmp_path, text: str) -> str:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    result = invoke("optimize", "--config", cfg, "--run-dir", tmp_path / "run", "--quiet")
    err = stderr_of(result).strip()
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(err.splitlines()) == 1, err
    assert not (tmp_path / "run").exists()
    return err


@pytest.mark.parametrize("text, expected", [
    ("evaluate:\n  figures: yes\n", "line 2: 'yes' is text in YAML 1.2, not a boolean; write true or false"),
    ("horizon:\n  steps: 16\n  steps: 17\n", "line 3: key 'steps' is given twice"),
    ("x: " + "[" * 5000 + "]" * 5000 + "\n", "line 1: nested deeper than 64 levels"),
    ("model:\n" + "".join("  " * (i + 1) + f"k{i}:\n" for i in range(5000)), "nested deeper than 64 levels"),
    ("merge: {<<: 1}\n", "not valid YAML at line 1 (while constructing a mapping, expected a mapping"),
    ("lol: &a [*a]\n", "line 1: alias *a is inside the node it names"),
    ("evaluate:\n  runs: 1e3\n", "evaluate.runs: input should be a valid integer, got 1000.0"),
])
def test_bad_yaml_is_one_line_exit_2(tmp_path, text, expected):
    err = one_line_exit_2(tmp_path, text)
    assert expected in err and str(tmp_path / "bad.yaml") in err, err


def test_a_bomb_config_is_one_line_exit_2_fast(tmp_path):
    t0 = time.perf_counter()
    err = one_line_exit_2(tmp_path, billion_laughs() + _tiny_text())
    assert "expands to more than 250,000 nodes" in err and time.perf_counter() - t0 < 10


def test_yaml_1_2_numbers_and_merge_keys_in_a_config_run(tmp_path):
    """Numbers as YAML 1.2 writes them reach the stage as those numbers; a merge key works."""
    text = (
        "model: {name: heat1d, params: {n: 010}}\n"            # 10, not octal 8
        "horizon: {steps: 016}\n"                              # 16, not 14
        "noise: &noise {process_cov: 1e0, measurement_cov: .1e1, initial_cov: 1.0}\n"
        "cost: {hold_start: 2e0}\n"
        "optimize:\n  method: lbfgsb\n  max_iter: 0o3\n  ensemble_size: 0x6\n  seed: 0\n  fd_step: 1e-3\n"
        "identify: {impulse: 1e-2, p: 3, q: 3, rank_tol: 1e-8}\n"
        "evaluate: {runs: 0200, figures: false}\n"
    )
    cfg_path = tmp_path / "cfg.yaml"
    cfg_path.write_text(text)
    cfg = load_config(cfg_path)
    assert (cfg.model.params["n"], cfg.horizon.steps, cfg.evaluate.runs) == (10, 16, 200)
    assert (cfg.optimize.max_iter, cfg.optimize.ensemble_size, cfg.optimize.fd_step) == (3, 6, 1e-3)
    assert (cfg.noise.measurement_cov, cfg.identify.impulse, cfg.identify.rank_tol) == (1.0, 0.01, 1e-8)
    # the same config with a merge key: anchors reused under another section
    merged = tmp_path / "merged.yaml"
    merged.write_text(text.replace("evaluate: {runs: 0200, figures: false}\n",
                                   "evaluate:\n  <<: {runs: 0200, figures: false, seed: 4}\n  seed: 1\n"))
    assert load_config(merged) == cfg
    run_dir = tmp_path / "run"
    result = invoke("optimize", "--config", cfg_path, "--run-dir", run_dir, "--quiet")
    assert result.exit_code == 0, result.output
    with h5py.File(run_dir / "nominal.h5") as fh:
        assert fh["u"].shape == (16, 5) and fh["x"].shape == (17, 10)
        stored = load_yaml_text(fh.attrs["config_yaml"], "nominal.h5")
    assert stored["optimize"]["fd_step"] == 1e-3 and stored["evaluate"]["runs"] == 200
