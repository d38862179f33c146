"""Plugin loading (model.factory: module or file, looked up beside the config) and the optional
metadata that CheckedModel validates (docs/models.md "Optional attributes")."""

from __future__ import annotations

import importlib
import pickle
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from soc_cli.errors import ModelError
from soc_cli.models import CheckedModel, build_model
from soc_cli.models.heat1d import Heat1D
from soc_cli.models.loading import file_module_name

PLUGIN = '''
import numpy as np

TAG = "{tag}"


class Chain:
    def __init__(self, n):
        self.n_x, self.n_u, self.n_y, self.dt = n, 1, 1, 0.1
        self.tag = TAG

    def initial_state(self):
        return np.zeros(self.n_x)

    def step(self, x, u, k):
        return 0.9 * x + u

    def observe(self, x):
        return x[:, :1]


def make(n=3):
    return Chain(n)
'''


def write(path: Path, source: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(textwrap.dedent(source))
    return path


@pytest.fixture(autouse=True)
def clean_imports(tmp_path):
    """Forget the plugins a test imported and any sys.path entry it left, so tests don't leak."""
    path_before = list(sys.path)
    modules_before = set(sys.modules)
    yield
    sys.path[:] = path_before
    root = str(tmp_path)
    for name in set(sys.modules) - modules_before:
        module = sys.modules[name]
        where = getattr(module, "__file__", None) or next(iter(getattr(module, "__path__", None) or []), "")
        if name.startswith("_soc_plugin_") or str(where).startswith(root):
            del sys.modules[name]
    importlib.invalidate_caches()


@pytest.fixture
def dirs(tmp_path, monkeypatch):
    """``(configs, elsewhere)``: the config file's directory, and the working directory (another one)."""
    configs, elsewhere = (tmp_path / "configs").resolve(), (tmp_path / "elsewhere").resolve()
    configs.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return configs, elsewhere


def model_error(spec: dict, **kwargs) -> str:
    with pytest.raises(ModelError) as info:
        build_model(spec, **kwargs)
    message = str(info.value)
    assert "\n" not in message
    return message


# -- "package.module:callable" --------------------------------------------------------------


def test_module_beside_the_config_is_found_through_base_dir(dirs):
    configs, _ = dirs
    write(configs / "slab_beside.py", PLUGIN.format(tag="beside"))
    path_before = list(sys.path)
    m = build_model({"factory": "slab_beside:make", "params": {"n": 4}}, base_dir=configs)
    assert (m.n_x, m.inner.tag) == (4, "beside")
    assert sys.path == path_before  # the directory was on sys.path only while it was built
    assert m.spec == {"factory": "slab_beside:make", "params": {"n": 4}}
    assert m.base_dir == str(configs)


def test_module_beside_the_config_without_base_dir_says_where_it_looked(dirs):
    configs, elsewhere = dirs
    write(configs / "slab_lost.py", PLUGIN.format(tag="lost"))
    message = model_error({"factory": "slab_lost:make"})
    assert message == (f"model.factory: cannot import module 'slab_lost' (looked in the installed packages "
                       f"and {elsewhere} (the working directory))")
    empty = configs / "empty"
    empty.mkdir()
    message = model_error({"factory": "slab_lost:make"}, base_dir=empty)
    assert message == (f"model.factory: cannot import module 'slab_lost' (looked in the installed packages, "
                       f"{empty} (beside the config) and {elsewhere} (the working directory))")


def test_module_in_the_working_directory_still_works_without_base_dir(dirs):
    _, elsewhere = dirs
    write(elsewhere / "slab_here.py", PLUGIN.format(tag="here"))
    assert build_model({"factory": "slab_here:make"}).inner.tag == "here"


def test_beside_the_config_comes_before_the_working_directory(dirs):
    configs, elsewhere = dirs
    write(configs / "slab_both.py", PLUGIN.format(tag="beside"))
    write(elsewhere / "slab_both.py", PLUGIN.format(tag="cwd"))
    assert build_model({"factory": "slab_both:make"}, base_dir=configs).inner.tag == "beside"


def test_package_beside_the_config_and_its_missing_submodule(dirs):
    configs, _ = dirs
    write(configs / "slabpkg" / "__init__.py", "")
    write(configs / "slabpkg" / "chain.py", PLUGIN.format(tag="pkg"))
    assert build_model({"factory": "slabpkg.chain:make"}, base_dir=configs).inner.tag == "pkg"
    message = model_error({"factory": "slabpkg.nothere:make"}, base_dir=configs)
    assert message == (f"model.factory: cannot import module 'slabpkg.nothere' (package 'slabpkg' "
                       f"({configs / 'slabpkg' / '__init__.py'}) has no module 'nothere')")


def test_module_that_raises_at_import_names_its_file_and_the_error(dirs):
    configs, _ = dirs
    source = write(configs / "slab_syntax.py", "def make(:\n    pass\n")
    message = model_error({"factory": "slab_syntax:make"}, base_dir=configs)
    assert message.startswith(f"model.factory: importing 'slab_syntax' ({source}) raised SyntaxError: ")
    dep = write(configs / "slab_dep.py", "import soc_no_such_dependency\n")
    message = model_error({"factory": "slab_dep:make"}, base_dir=configs)
    assert message == (f"model.factory: importing 'slab_dep' ({dep}) raised ModuleNotFoundError: "
                       "No module named 'soc_no_such_dependency'")


def test_module_without_the_callable():
    message = model_error({"factory": "tests.plugins.metadata:nope"})
    where = Path(__file__).parent / "plugins" / "metadata.py"
    assert message == f"model.factory: module 'tests.plugins.metadata' ({where}) has no callable 'nope'"


@pytest.mark.parametrize("factory", ["slab:", ":make", "slab:make:more", "two words:make", "slab:ma-ke"])
def test_malformed_factory(factory):
    assert model_error({"factory": factory}).startswith(
        "model.factory: expected 'package.module:callable' or 'path/to/file.py:callable', got ")


# -- "path/to/file.py:callable" ---------------------------------------------------------------


def test_file_relative_to_the_config_then_the_working_directory(dirs):
    configs, elsewhere = dirs
    write(configs / "plugins" / "plate.py", PLUGIN.format(tag="beside"))
    write(elsewhere / "plugins" / "cwd_plate.py", PLUGIN.format(tag="cwd"))
    path_before = list(sys.path)
    assert build_model({"factory": "plugins/plate.py:make"}, base_dir=configs).inner.tag == "beside"
    assert build_model({"factory": "plugins/cwd_plate.py:make"}, base_dir=configs).inner.tag == "cwd"
    assert build_model({"factory": "plugins/cwd_plate.py:make"}).inner.tag == "cwd"
    assert sys.path == path_before


def test_file_by_absolute_path(dirs, tmp_path):
    source = write(tmp_path / "far" / "away.py", PLUGIN.format(tag="far"))
    assert build_model({"factory": f"{source}:make", "params": {"n": 2}}).n_x == 2


def test_file_not_found_says_where_it_looked(dirs):
    configs, elsewhere = dirs
    message = model_error({"factory": "plugins/plate.py:make"}, base_dir=configs)
    assert message == (f"model.factory: file 'plugins/plate.py' not found (looked in {configs} (beside the config) "
                       f"and {elsewhere} (the working directory))")
    assert model_error({"factory": "plugins/plate.py:make"}) == (
        f"model.factory: file 'plugins/plate.py' not found (looked in {elsewhere} (the working directory))")
    assert model_error({"factory": f"{configs}/gone.py:make"}) == f"model.factory: file '{configs}/gone.py' not found"


def test_file_imports_its_sibling_module(dirs):
    configs, _ = dirs
    write(configs / "plugins" / "plate_parts.py", "SIZE = 5\n")
    write(configs / "plugins" / "plate.py", PLUGIN.format(tag="sib") + "\nfrom plate_parts import SIZE\n\n"
          "def make_sized():\n    return Chain(SIZE)\n")
    path_before = list(sys.path)
    assert build_model({"factory": "plugins/plate.py:make_sized"}, base_dir=configs).n_x == 5
    assert sys.path == path_before


def test_file_that_raises_at_import_names_the_file_and_the_inner_error(dirs):
    configs, _ = dirs
    source = write(configs / "plugins" / "plate.py", "import soc_no_such_dependency\n")
    message = model_error({"factory": "plugins/plate.py:make"}, base_dir=configs)
    assert message == (f"model.factory: importing 'plate' ({source}) raised ModuleNotFoundError: "
                       "No module named 'soc_no_such_dependency'")
    assert file_module_name(source) not in sys.modules  # a failed import is not cached: fix it, and it loads
    write(source, PLUGIN.format(tag="fixed"))
    assert build_model({"factory": "plugins/plate.py:make"}, base_dir=configs).inner.tag == "fixed"


def test_file_without_the_callable(dirs):
    configs, _ = dirs
    source = write(configs / "plugins" / "plate.py", PLUGIN.format(tag="x") + "\nmake_later = 3\n")
    message = model_error({"factory": "plugins/plate.py:make_plate"}, base_dir=configs)
    assert message == f"model.factory: module 'plate' ({source}) has no callable 'make_plate'"
    message = model_error({"factory": "plugins/plate.py:make_later"}, base_dir=configs)
    assert message.startswith(f"model.factory: module 'plate' ({source}) has no callable 'make_later'")


def test_same_file_twice_is_the_same_module(dirs):
    configs, _ = dirs
    source = write(configs / "plugins" / "plate.py", PLUGIN.format(tag="once") + "\nLOADS = []\nLOADS.append(1)\n")
    first = build_model({"factory": "plugins/plate.py:make"}, base_dir=configs)
    second = build_model({"factory": f"{configs}/plugins/../plugins/plate.py:make"})
    module = sys.modules[file_module_name(source)]
    assert type(first.inner) is type(second.inner)
    assert type(first.inner).__module__ == module.__name__ and module.LOADS == [1]


def test_file_plugin_with_a_dataclass_pickles_and_rebuilds_from_its_spec(dirs, tmp_path, monkeypatch):
    configs, _ = dirs
    write(configs / "plugins" / "plate.py", '''
        from __future__ import annotations
        from dataclasses import dataclass
        import numpy as np

        @dataclass
        class Plate:
            n_x: int = 4
            n_u: int = 1
            n_y: int = 1
            dt: float = 0.1

            def initial_state(self):
                return np.ones(self.n_x)

            def step(self, x, u, k):
                return x + u

            def observe(self, x):
                return x[:, :1]
        ''')
    m = build_model({"factory": "plugins/plate.py:Plate", "params": {"n_x": 6}}, base_dir=configs)
    clone = pickle.loads(pickle.dumps(m.inner))
    assert type(clone) is type(m.inner) and clone.n_x == 6
    monkeypatch.chdir(tmp_path)  # a worker elsewhere rebuilds it from what the model records
    again = build_model(m.spec, base_dir=m.base_dir)
    assert type(again.inner) is type(m.inner) and again.n_x == 6 and again.spec == m.spec


def test_base_dir_must_be_a_directory(dirs):
    configs, _ = dirs
    config = write(configs / "run.yaml", "model: {}\n")
    with pytest.raises(ValueError, match="base_dir"):
        build_model({"name": "heat1d"}, base_dir=config)


# -- optional metadata --------------------------------------------------------------------------


def tagged(**attributes) -> CheckedModel:
    return build_model({"factory": "tests.plugins.metadata:tagged", "params": attributes})


def test_metadata_defaults_when_absent():
    m = tagged(n=4)
    assert m.coords is None and m.grid_shape is None
    assert (m.state_name, m.state_unit, m.input_name, m.coords_unit) == ("state", "", "input", "index")
    assert m.u_lower is None and m.u_upper is None
    assert m.input_names == ["u0", "u1"] and m.output_names == ["y0"]
    assert tagged(n=4, coords=[0.0, 1.0, 2.0, 3.0]).coords_unit == "m"


def test_metadata_given_is_kept():
    m = tagged(n=4, coords=[[0, 0], [0, 1], [1, 0], [1, 1]], grid_shape=[2, 2], state_name="height",
               state_unit="mm", input_name="pump rate", coords_unit="cm", u_lower=[0, -1], u_upper=[1, np.inf],
               input_names=("left", "right"), output_names=["gauge"])
    assert m.coords.shape == (4, 2) and m.coords.dtype == np.float64 and not m.coords.flags.writeable
    assert m.grid_shape == (2, 2)
    assert (m.state_name, m.state_unit, m.input_name, m.coords_unit) == ("height", "mm", "pump rate", "cm")
    np.testing.assert_array_equal(m.u_upper, [1, np.inf])
    assert m.input_names == ["left", "right"] and m.output_names == ["gauge"]
    assert tagged(n=6, coords=np.zeros((6, 1)), grid_shape=(6,)).coords.shape == (6, 1)
    assert tagged(n=6, coords=np.arange(6.0), grid_shape=(2, 3)).grid_shape == (2, 3)


def test_metadata_does_not_freeze_the_models_own_arrays():
    coords = np.arange(4.0)
    m = tagged(n=4, coords=coords)
    assert coords.flags.writeable and m.coords is not coords


@pytest.mark.parametrize(
    "attributes, fragments",
    [
        ({"coords": [0.0, 1.0, 2.0]}, ("coords", "(4,) or (4, d) with d >= 1", "got shape (3,)")),
        ({"coords": np.zeros((4, 0))}, ("coords", "got shape (4, 0)")),
        ({"coords": np.zeros((4, 2, 1))}, ("coords", "got shape (4, 2, 1)")),
        ({"coords": [0.0, 1.0, np.nan, 3.0]}, ("coords", "finite", "non-finite")),
        ({"coords": ["a", "b", "c", "d"]}, ("coords", "finite floats")),
        ({"grid_shape": (2, 3)}, ("grid_shape", "product is n_x = 4", "(2, 3) (product 6)")),
        ({"grid_shape": (2, -2)}, ("grid_shape", "positive integers")),
        ({"grid_shape": (2.0, 2.0)}, ("grid_shape", "positive integers")),
        ({"grid_shape": "2x2"}, ("grid_shape", "tuple")),
        ({"coords": np.zeros((4, 3)), "grid_shape": (2, 2)}, ("coords", "(4, 2)", "grid_shape (2, 2)", "(4, 3)")),
        ({"state_unit": 3}, ("state_unit", "a string", "int")),
        ({"state_name": ["T"]}, ("state_name", "a string")),
        ({"input_name": b"heat"}, ("input_name", "a string")),
        ({"coords_unit": "m"}, ("coords_unit", "coords is not")),
        ({"u_lower": [0.0]}, ("u_lower", "(2,)", "shape (1,)")),
        ({"u_upper": [1.0, np.nan]}, ("u_upper", "NaN")),
        ({"u_lower": [0.0, 2.0], "u_upper": [1.0, 1.0]}, ("u_lower", "u_upper", "must not exceed")),
        ({"input_names": ["a"]}, ("input_names", "a list of 2 strings")),
        ({"input_names": ["a", 2]}, ("input_names", "a list of 2 strings")),
        ({"input_names": "ab"}, ("input_names", "a list of 2 strings")),
        ({"output_names": ["a", "b"]}, ("output_names", "a list of 1 strings")),
    ],
)
def test_bad_metadata_names_the_attribute_and_what_was_expected(attributes, fragments):
    with pytest.raises(ModelError) as info:
        tagged(n=4, **attributes)
    message = str(info.value)
    assert message.startswith("model tests.plugins.metadata:tagged: optional attribute")
    for fragment in fragments:
        assert fragment in message


def test_heat1d_metadata():
    m = build_model({"name": "heat1d", "params": {"n": 10}})
    assert (m.state_name, m.state_unit, m.input_name, m.coords_unit) == ("temperature", "°F", "heater input", "m")
    np.testing.assert_allclose(m.coords, np.arange(10) * 0.06)
    assert m.grid_shape is None and len(m.input_names) == m.n_u == 5 and len(m.output_names) == m.n_y == 5
    assert m.spec == {"name": "heat1d", "params": {"n": 10}} and m.base_dir is None
    assert Heat1D.state_unit == "°F"
