"""Tests of method discovery: real third-party distributions found through their entry points.

The plugins under ``tests/plugins/`` are ``sys.path`` directories with a package and a hand-written
``.dist-info`` (see its README), so :mod:`importlib.metadata` discovers them exactly as it would an
installed wheel, and nothing in fsbench names them.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner

from fsbench import registry
from fsbench.cli import cli
from fsbench.errors import FsbenchError, UnknownNameError
from fsbench.registry import MethodCollisionError, MethodConfigError, PluginLoadError

PLUGINS = Path(__file__).parent / "plugins"

AddPlugins = Callable[..., None]
PLUGIN_PACKAGES = ("fsbench_example_plugin", "fsbench_broken_plugin", "fsbench_rival_plugin")


@pytest.fixture
def plugins(monkeypatch: pytest.MonkeyPatch) -> Iterator[AddPlugins]:
    """Put plugin directories on ``sys.path`` (``plugins("example", "broken")``), then undo everything:
    the path, the imported plugin modules and the registry's cached scan."""

    def add(*dirs: str | Path) -> None:
        for d in dirs:
            monkeypatch.syspath_prepend(str(d if isinstance(d, Path) else PLUGINS / d))
        registry.refresh()

    yield add
    monkeypatch.undo()
    for mod in [m for m in sys.modules if m.split(".")[0] in PLUGIN_PACKAGES]:
        del sys.modules[mod]
    registry.refresh()


def test_third_party_distribution_discovered(plugins: AddPlugins) -> None:
    assert "example" not in registry.available_methods()
    plugins("example")
    entry = registry.get_method("example")
    assert entry.value == "fsbench_example_plugin:MeanAction"
    assert (entry.distribution, entry.version) == ("fsbench-example-plugin", "0.3.0")
    assert "fsbench_example_plugin" not in sys.modules  # listing imports nothing
    assert entry.description.startswith("Predicts the mean support action")
    cls = registry.load_method("example")
    assert cls.__name__ == "MeanAction" and cls.uses_folds is False


def test_unknown_name_suggests_closest(plugins: AddPlugins) -> None:
    plugins("example")
    with pytest.raises(UnknownNameError) as info:
        registry.get_method("exampel")
    assert info.value.suggestions[0] == "example"
    assert "Did you mean 'example'" in str(info.value)
    assert "fsbench methods list" in str(info.value)


def test_import_error_reported_by_name_others_still_load(plugins: AddPlugins) -> None:
    plugins("example", "broken")
    methods = registry.available_methods()
    assert {"example", "broken-import", "not-a-method", "bad-ref"} <= set(methods)
    with pytest.raises(PluginLoadError) as info:
        registry.load_method("broken-import")
    text = str(info.value)
    assert "'broken-import'" in text and "fsbench-broken-plugin" in text and "libmissing" in text
    assert isinstance(info.value.cause, ImportError)
    assert methods["broken-import"].description.startswith("(failed to load: ImportError")
    assert registry.load_method("example").__name__ == "MeanAction"


def test_protocol_violation_and_bad_reference(plugins: AddPlugins) -> None:
    plugins("broken")
    with pytest.raises(PluginLoadError, match="does not implement the fsbench Method protocol.*Config"):
        registry.load_method("not-a-method")
    with pytest.raises(PluginLoadError, match="module:Class"):
        registry.load_method("bad-ref")


def test_collision_between_distributions_rejected(plugins: AddPlugins) -> None:
    plugins("example", "rival")
    assert "example" not in registry.available_methods()
    assert "rival-ok" in registry.available_methods()  # the rival's other method is unaffected
    for call in (registry.get_method, registry.load_method):
        with pytest.raises(MethodCollisionError) as info:
            call("example")
        assert set(info.value.distributions) == {"fsbench-example-plugin", "fsbench-rival-plugin"}
        assert "fsbench-example-plugin" in str(info.value) and "fsbench-rival-plugin" in str(info.value)
    assert isinstance(info.value, FsbenchError)
    assert set(registry.method_collisions()) == {"example"}


def test_same_distribution_twice_is_not_a_collision(plugins: AddPlugins, tmp_path: Path) -> None:
    """A directory repeated on sys.path, or a second copy of the same distribution elsewhere."""
    copy_dir = tmp_path / "example-copy"
    shutil.copytree(PLUGINS / "example", copy_dir)
    plugins("example", "example", copy_dir)
    assert registry.method_collisions() == {}
    assert registry.get_method("example").distribution == "fsbench-example-plugin"


def test_refresh_sees_runtime_changes(plugins: AddPlugins, monkeypatch: pytest.MonkeyPatch) -> None:
    plugins()
    before = registry.available_methods()
    monkeypatch.syspath_prepend(str(PLUGINS / "example"))
    assert registry.available_methods() == before  # cached until refresh()
    registry.refresh()
    assert "example" in registry.available_methods()


def test_instantiate_overrides_change_hash(plugins: AddPlugins) -> None:
    plugins("example")
    method, config, h = registry.instantiate("example")
    assert config.scale == 1.0 and method.config is config
    _, config2, h2 = registry.instantiate("example", {"scale": "0.5", "clip": "false"})
    assert (config2.scale, config2.clip) == (0.5, False)
    assert h2 != h and len(h) == 16
    assert registry.instantiate("example")[2] == h  # stable
    # The hash includes the plugin's version: a new release starts new results.
    entry = registry.get_method("example")
    bumped = registry.MethodEntry(entry.name, entry.value, entry.distribution, "0.4.0")
    assert registry.config_hash("example", bumped, config) != h


def test_bad_override_key_and_value(plugins: AddPlugins) -> None:
    plugins("example")
    with pytest.raises(UnknownNameError) as info:
        registry.instantiate("example", {"scael": "2"})
    text = str(info.value)
    assert "config key of method 'example'" in text and "'scale'" in text
    assert "fsbench methods show example" in text
    with pytest.raises(MethodConfigError, match="scale"):
        registry.instantiate("example", {"scale": "big"})


def test_field_docs_from_source(plugins: AddPlugins) -> None:
    plugins("example")
    fields = {f.name: f for f in registry.config_fields(registry.load_method("example"))}
    assert fields["scale"].doc == "Multiplier applied to the mean support action."
    assert fields["scale"].default == "1.0"
    assert fields["name_tag"].doc == ""  # no docstring: nothing, not the next field's


def test_cli_methods_list(plugins: AddPlugins) -> None:
    plugins("example", "broken")
    result = CliRunner().invoke(cli, ["methods", "list"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    example = next(line for line in lines if line.startswith("example "))
    assert "fsbench-example-plugin" in example and "0.3.0" in example and "Predicts the mean" in example
    broken = next(line for line in lines if line.startswith("broken-import "))
    assert "ERROR" in broken and "libmissing" in broken
    assert "ERROR" in next(line for line in lines if line.startswith("not-a-method "))


def test_cli_methods_list_shows_collision(plugins: AddPlugins) -> None:
    plugins("example", "rival")
    result = CliRunner().invoke(cli, ["methods", "list"])
    assert result.exit_code == 0, result.output
    row = next(line for line in result.output.splitlines() if line.startswith("example "))
    assert "ERROR" in row and "fsbench-example-plugin" in row and "fsbench-rival-plugin" in row
    assert any(line.startswith("rival-ok ") for line in result.output.splitlines())


def test_cli_methods_show(plugins: AddPlugins) -> None:
    plugins("example")
    result = CliRunner().invoke(cli, ["methods", "show", "example"])
    assert result.exit_code == 0, result.output
    assert "example = fsbench_example_plugin:MeanAction" in result.output
    assert "fsbench-example-plugin 0.3.0" in result.output
    assert "Multiplier applied to the mean support action." in result.output
    result = CliRunner().invoke(cli, ["methods", "show", "exampel"])
    assert isinstance(result.exception, UnknownNameError)


def test_plugin_passes_check_method(plugins: AddPlugins) -> None:
    """The example plugin is a real method: the conformance checker accepts it by registered name."""
    from fsbench.testing import check_method

    plugins("example")
    assert "no_carry_over" in check_method("example").passed
