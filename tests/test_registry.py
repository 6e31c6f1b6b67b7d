"""Plugin registry: entry-point discovery, broken plugins, duplicates, autoload switch."""

from __future__ import annotations

import subprocess
import sys
import types
from importlib import metadata
from pathlib import Path

import pytest

import apekit
from apekit import registry as reg
from apekit.errors import PluginError, UnknownPluginError
from apekit.hookspecs import hookimpl

REPO = Path(__file__).resolve().parents[1]


class FakeDist:
    def __init__(self, name: str, version: str = "1.0"):
        self.metadata = {"Name": name}
        self.version = version


class FakeEntryPoint:
    """Stands in for importlib.metadata.EntryPoint (name, dist, load)."""

    def __init__(self, name: str, obj=None, dist: str = "thirdparty", error: Exception | None = None):
        self.name, self._obj, self._error = name, obj, error
        self.dist = FakeDist(dist)

    def load(self):
        if self._error is not None:
            raise self._error
        return self._obj


def _plugin(expert_names, router_names=()):
    mod = types.ModuleType("fake_plugin_" + "_".join(expert_names + tuple(router_names)))

    @hookimpl
    def apekit_register_experts(registry):
        for n in expert_names:
            registry.register_expert(n, lambda **kw: ("expert", kw))

    @hookimpl
    def apekit_register_routers(registry):
        for n in router_names:
            registry.register_router(n, lambda **kw: ("router", kw))

    mod.apekit_register_experts = apekit_register_experts
    mod.apekit_register_routers = apekit_register_routers
    return mod


def test_builtins_are_registered_through_entry_points():
    eps = {ep.name: ep for ep in metadata.entry_points(group="apekit")}
    for name in ("constvel", "mtr", "wayformer"):
        assert name in eps, f"built-in plugin {name} has no entry point"
        assert eps[name].dist.metadata["Name"] == "apekit"
    experts = apekit.list_experts()
    assert {"constvel", "constacc", "constturn", "mtr", "wayformer"} <= set(experts)
    by_name = {e.name: e for e in reg.registry_entries()}
    assert by_name["constvel"].distribution.startswith("apekit ")
    assert by_name["constvel"].plugin == "constvel"


def test_create_expert_and_unknown_name():
    cv = apekit.create_expert("constvel", future_len=12)
    assert cv.future_len == 12
    with pytest.raises(UnknownPluginError, match="unknown expert 'nope'.*constvel"):
        apekit.create_expert("nope")
    assert apekit.list_experts("const*") == ["constacc", "constturn", "constvel"]


def test_fake_distribution_discovery_and_routers():
    r = reg.load_registry(entry_points=[FakeEntryPoint("fake", _plugin(("a1",), ("r1",)))])
    assert [e.name for e in r.entries("expert")] == ["a1"]
    assert [e.name for e in r.entries("router")] == ["r1"]
    assert r.get("expert", "a1").distribution == "thirdparty 1.0"


def test_broken_plugin_is_reported_by_name_and_does_not_break_others():
    eps = [FakeEntryPoint("broken", error=ImportError("no module named shiny"), dist="shiny-plugin"),
           FakeEntryPoint("good", _plugin(("g1",)))]
    before = apekit.plugin_errors()
    with pytest.warns(RuntimeWarning, match="broken.*shiny-plugin.*no module named shiny"):
        r = reg.load_registry(entry_points=eps)
    assert [e.name for e in r.entries("expert")] == ["g1"]
    assert len(r.load_errors) == 1 and "shiny-plugin" in r.load_errors[0]  # this registry's own
    assert apekit.plugin_errors() == before  # the process-wide registry's errors are untouched


def test_plugin_errors_reports_a_broken_entry_point(monkeypatch):
    """Public API: with a broken and a good third-party entry point installed beside apekit's
    (``importlib.metadata.entry_points`` faked), ``apekit.plugin_errors()`` on the process-wide
    registry reports exactly the broken one with its name, distribution and error; the good
    plugin and the built-ins are still registered; after a clean reload the list is empty."""
    eps = [FakeEntryPoint("broken", error=ImportError("no module named shiny"), dist="shiny-plugin"),
           FakeEntryPoint("good", _plugin(("g1",)))]
    real = metadata.entry_points

    def entry_points(**kw):
        found = real(**kw)
        return list(found) + eps if kw.get("group") == "apekit" else found

    try:
        with monkeypatch.context() as m:
            m.setattr(metadata, "entry_points", entry_points)
            reg.reset_registry()
            with pytest.warns(RuntimeWarning, match="broken"):
                errors = apekit.plugin_errors()
            assert len(errors) == 1, errors
            assert "'broken'" in errors[0] and "shiny-plugin 1.0" in errors[0]
            assert "ImportError" in errors[0] and "no module named shiny" in errors[0]
            assert {"g1", "constvel", "mtr"} <= set(apekit.list_experts())
            errors.clear()  # a copy: the registry's record is not changed through it
            assert len(apekit.plugin_errors()) == 1
        reg.reset_registry()
        assert apekit.plugin_errors() == []
    finally:
        reg.reset_registry()


def test_plugin_whose_hook_raises_is_named():
    mod = types.ModuleType("raising")

    @hookimpl
    def apekit_register_experts(registry):
        raise RuntimeError("boom")

    mod.apekit_register_experts = apekit_register_experts
    with pytest.warns(RuntimeWarning, match="raiser.*boom"):
        r = reg.load_registry(entry_points=[FakeEntryPoint("raiser", mod)])
    assert r.entries() == []


def test_duplicate_names_raise_naming_both_plugins():
    eps = [FakeEntryPoint("one", _plugin(("same",))), FakeEntryPoint("two", _plugin(("same",)))]
    with pytest.raises(PluginError, match="duplicate expert name 'same'.*'one'.*'two'"):
        reg.load_registry(entry_points=eps)


def test_autoload_can_be_disabled_and_plugins_blocked(monkeypatch):
    eps = [FakeEntryPoint("third", _plugin(("t1",))),
           FakeEntryPoint("builtin", _plugin(("b1",)), dist="apekit")]
    monkeypatch.setenv("APEKIT_DISABLE_PLUGIN_AUTOLOAD", "1")
    r = reg.load_registry(entry_points=eps)
    assert [e.name for e in r.entries()] == ["b1"]
    monkeypatch.delenv("APEKIT_DISABLE_PLUGIN_AUTOLOAD")
    monkeypatch.setenv("APEKIT_BLOCK_PLUGINS", "builtin")
    r = reg.load_registry(entry_points=eps)
    assert [e.name for e in r.entries()] == ["t1"]


def test_import_apekit_does_not_load_plugins():
    code = "import sys, apekit; print(any(m.startswith('apekit_plugins') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.fixture(scope="session")
def installed_example_plugin(tmp_path_factory):
    """pip-installs examples/third_party_plugin into a private target directory."""
    target = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(REPO / "examples" / "third_party_plugin")],
        capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stderr
    return target


def test_third_party_example_plugin_found_through_entry_point(installed_example_plugin, monkeypatch):
    monkeypatch.syspath_prepend(str(installed_example_plugin))
    reg.reset_registry()
    try:
        assert "decayvel" in apekit.list_experts()
        entry = {e.name: e for e in reg.registry_entries()}["decayvel"]
        assert entry.distribution == "apekit-decay-plugin 0.1.0"
        from apekit.testing.checks import check_expert

        check_expert(apekit.create_expert("decayvel", future_len=20))
    finally:
        reg.reset_registry()
