"""``apekit list``: every registered expert and router, each with the distribution providing it
(read here from the installed entry points' metadata), and a third-party plugin's own
distribution; a plugin that fails to import is a warning on stderr, not a failure."""

from __future__ import annotations

import json
import subprocess
import sys
import types
from importlib import metadata
from pathlib import Path

import pytest

import apekit
from apekit import cli
from apekit import registry as reg
from apekit.hookspecs import hookimpl


def _installed_distributions() -> dict:
    """Entry-point name (the plugin) → ``"<distribution> <version>"``, from importlib.metadata."""
    return {ep.name: f"{ep.dist.metadata['Name']} {ep.dist.version}" for ep in metadata.entry_points(group="apekit")}


def _sections(out: str) -> dict:
    """``{"experts": {name: line}, "routers": {name: line}}`` of the plain-text listing."""
    sections, current = {}, None
    for line in out.splitlines():
        if line.endswith(":") and not line.startswith(" "):
            current = line[:-1]
            sections[current] = {}
        elif line.strip() and current is not None:
            sections[current][line.split()[0]] = line
    return sections


@pytest.fixture()
def fresh_registry():
    """The process-wide registry reloaded from the installed entry points, before and after."""
    reg.reset_registry()
    yield
    reg.reset_registry()


def test_list_names_every_expert_and_router_with_its_distribution(capsys, fresh_registry):
    """Exit 0; every name of ``list_experts()`` in the experts section and of ``list_routers()``
    in the routers section, nothing else, each line with the distribution of the entry point
    that registered it; no warning on stderr."""
    rc = cli.main(["list"])
    out, err = capsys.readouterr()
    assert rc == 0
    assert err == "", err
    sections = _sections(out)
    assert set(sections) == {"experts", "routers"}
    assert sorted(sections["experts"]) == apekit.list_experts()
    assert sorted(sections["routers"]) == apekit.list_routers()
    assert {"constvel", "mtr", "wayformer"} <= set(sections["experts"])
    assert {"learned", "oracle"} <= set(sections["routers"])
    dists = _installed_distributions()
    plugin_of = {(e.kind, e.name): e.plugin for e in reg.registry_entries()}
    for kind in ("expert", "router"):
        for name, line in sections[kind + "s"].items():
            dist = dists[plugin_of[(kind, name)]]
            assert line.split()[1:3] == dist.split(), (line, dist)
    assert dists["mtr"] == f"apekit {metadata.version('apekit')}"


def test_list_json_has_kind_name_and_distribution(capsys, fresh_registry):
    """``--json``: one object per expert and router, with kind, plugin and distribution."""
    assert cli.main(["list", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert sorted(r["name"] for r in rows if r["kind"] == "expert") == apekit.list_experts()
    assert sorted(r["name"] for r in rows if r["kind"] == "router") == apekit.list_routers()
    dists = _installed_distributions()
    for r in rows:
        assert r["distribution"] == dists[r["plugin"]], r


def test_console_script_lists(tmp_path):
    """The installed ``apekit`` console script runs ``list`` in a fresh process: exit 0, both
    sections, the built-ins named."""
    script = Path(sys.executable).with_name("apekit")
    assert script.is_file(), f"console script not installed beside {sys.executable}"
    proc = subprocess.run([str(script), "list"], capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    sections = _sections(proc.stdout)
    assert {"constvel", "constacc", "constturn", "mtr", "wayformer"} <= set(sections["experts"])
    assert {"learned", "oracle", "bootstrap"} <= set(sections["routers"])
    assert "Traceback" not in proc.stderr


class _Dist:
    def __init__(self, name: str, version: str):
        self.metadata = {"Name": name}
        self.version = version


class _EntryPoint:
    """A stand-in for an installed entry point: name, dist, load()."""

    def __init__(self, name: str, dist: _Dist, obj=None, error: Exception | None = None):
        self.name, self.dist, self._obj, self._error = name, dist, obj, error

    def load(self):
        if self._error is not None:
            raise self._error
        return self._obj


def _third_party_module() -> types.ModuleType:
    mod = types.ModuleType("acme_forecast_plugin")

    @hookimpl
    def apekit_register_experts(registry):
        registry.register_expert("acme_expert", lambda **kw: None, description="an ACME expert")

    @hookimpl
    def apekit_register_routers(registry):
        registry.register_router("acme_router", lambda **kw: None, description="an ACME router")

    mod.apekit_register_experts = apekit_register_experts
    mod.apekit_register_routers = apekit_register_routers
    return mod


def test_list_shows_third_party_distribution_and_warns_on_broken_plugin(capsys, monkeypatch, fresh_registry):
    """With a third-party distribution installed beside apekit (entry points faked), its expert
    and router are listed with *its* distribution and version; a plugin whose import fails is
    one ``warning:`` line on stderr naming it and its distribution, and the command still exits 0."""
    extra = [_EntryPoint("acme", _Dist("acme-forecast", "2.3.1"), obj=_third_party_module()),
             _EntryPoint("shiny", _Dist("shiny-plugin", "0.4"), error=ImportError("no module named shiny_core"))]
    real = metadata.entry_points

    def entry_points(**kw):
        found = real(**kw)
        return list(found) + extra if kw.get("group") == "apekit" else found

    monkeypatch.setattr(metadata, "entry_points", entry_points)
    with pytest.warns(RuntimeWarning, match="shiny"):
        rc = cli.main(["list"])
    out, err = capsys.readouterr()
    assert rc == 0
    sections = _sections(out)
    assert sections["experts"]["acme_expert"].split()[1:3] == ["acme-forecast", "2.3.1"]
    assert sections["routers"]["acme_router"].split()[1:3] == ["acme-forecast", "2.3.1"]
    assert sections["experts"]["mtr"].split()[1] == "apekit"
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("warning: ") and "'shiny'" in lines[0] and "shiny-plugin 0.4" in lines[0]
    assert "no module named shiny_core" in lines[0]
