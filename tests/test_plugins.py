"""Plugin discovery through real entry points: a third-party package is found exactly like the
built-ins, a broken one is reported while the others still load, strict mode makes it an error."""
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import rsadapt
from rsadapt.cli.main import main
from rsadapt.errors import PluginError, RegistryError
from rsadapt.plugins import PluginHost

GOOD_PLUGIN = '''
import torch
from rsadapt import Capabilities, StereoOutput, hookimpl


class ConstantNet(torch.nn.Module):
    def __init__(self, disp_range, in_chans, value=1.5):
        super().__init__()
        self.disp_range, self.in_chans = disp_range, in_chans
        self.value = torch.nn.Parameter(torch.tensor(float(value)))

    def forward(self, left, right):
        b, _, h, w = left.shape
        return StereoOutput(self.value.expand(b, 1, h, w))


def constant_net(disp_range, in_chans, **kw):
    return ConstantNet(disp_range, in_chans, **kw)


@hookimpl
def rsadapt_register_models(registry):
    registry.register("acme_constant", "acme_stereo:constant_net",
                      capabilities=Capabilities(signed_range=True, divisor=1, default_range=(-8, 8)),
                      description="third-party test network")
'''


def _install_fake_dist(site: Path, dist: str, entry_name: str, module: str, source: str) -> None:
    (site / f"{module}.py").write_text(textwrap.dedent(source))
    info = site / f"{dist}-1.2.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.2.3\n")
    (info / "entry_points.txt").write_text(f"[rsadapt]\n{entry_name} = {module}\n")


@pytest.fixture
def fake_site(tmp_path, monkeypatch):
    site = tmp_path / "site"
    site.mkdir()
    _install_fake_dist(site, "acme_stereo", "acme", "acme_stereo", GOOD_PLUGIN)
    _install_fake_dist(site, "broken_stereo", "broken", "broken_stereo", "raise ImportError('no CUDA here')\n")
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.delenv("RSADAPT_STRICT_PLUGINS", raising=False)
    monkeypatch.delenv("RSADAPT_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    yield site
    monkeypatch.undo()  # restore sys.path and the environment before reloading the real plugins
    sys.modules.pop("acme_stereo", None)
    sys.modules.pop("broken_stereo", None)
    rsadapt.reload_plugins()


def test_third_party_entry_point_registers_model(fake_site, capsys):
    with pytest.warns(RuntimeWarning, match="broken"):
        rsadapt.reload_plugins()
    assert "acme_constant" in rsadapt.list_models()
    assert rsadapt.list_models("acme_*") == ["acme_constant"]
    model = rsadapt.create_model("acme_constant", disp_range=(-4, 4), value=2.5)
    import torch

    out = model(torch.zeros(2, 3, 5, 7), torch.zeros(2, 3, 5, 7))
    assert out.disparity.shape == (2, 1, 5, 7)
    assert float(out.disparity[0, 0, 0, 0].detach()) == 2.5
    assert model.disp_range == (-4, 4)
    infos = {p.name: p for p in rsadapt.list_plugins()}
    assert infos["acme"].status == "loaded" and infos["acme"].version == "1.2.3"
    assert infos["broken"].status == "failed" and "no CUDA here" in infos["broken"].error
    # built-ins come through the very same path
    assert infos["datasets"].status == "loaded"

    capsys.readouterr()
    assert main(["models", "acme*", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == ["acme_constant"] and rows[0]["plugin"] == "acme"
    assert rows[0]["default_range"] == [-8, 8]
    assert main(["plugins", "--json"]) == 0
    plugins = {p["name"]: p for p in json.loads(capsys.readouterr().out)}
    assert plugins["broken"]["status"] == "failed"


def test_strict_mode_makes_a_broken_plugin_an_error(fake_site, monkeypatch):
    monkeypatch.setenv("RSADAPT_STRICT_PLUGINS", "1")
    with pytest.raises(PluginError, match="broken"):
        rsadapt.reload_plugins()


def test_disable_autoload_skips_entry_points(fake_site, monkeypatch):
    monkeypatch.setenv("RSADAPT_DISABLE_PLUGIN_AUTOLOAD", "1")
    rsadapt.reload_plugins()
    assert rsadapt.list_models() == []
    assert rsadapt.list_plugins() == []


def test_models_cli_in_a_subprocess_sees_the_entry_point(fake_site):
    env_path = str(fake_site)
    code = "import sys; sys.path.insert(0, %r); from rsadapt.cli.main import main; sys.exit(main(['models', 'acme*']))" % env_path
    proc = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "acme_constant" in proc.stdout and "third-party test network" in proc.stdout


class _Dup:
    @rsadapt.hookimpl
    def rsadapt_register_models(self, registry):
        registry.register("dup_net", lambda disp_range, in_chans: None)


class _DupAgain(_Dup):
    pass


def test_duplicate_names_name_both_plugins(monkeypatch):
    monkeypatch.setenv("RSADAPT_STRICT_PLUGINS", "1")
    host = PluginHost()
    host.register_plugin(_Dup(), "first_plugin")
    with pytest.raises(PluginError, match="first_plugin.*second_plugin"):
        host.register_plugin(_DupAgain(), "second_plugin")


def test_bad_registration_is_reported_and_rolled_back(monkeypatch):
    monkeypatch.delenv("RSADAPT_STRICT_PLUGINS", raising=False)

    class Half:
        @rsadapt.hookimpl
        def rsadapt_register_models(self, registry):
            registry.register("half_ok", "x:y")
            registry.register("bad.name", "x:y")

    host = PluginHost()
    with pytest.warns(RuntimeWarning, match="invalid architecture name 'bad.name'"):
        info = host.register_plugin(Half(), "half")
    assert info.status == "failed"
    assert "half_ok" not in host.models  # nothing half-registered stays behind


def test_hook_with_unknown_name_is_rejected_by_check_pending(monkeypatch):
    monkeypatch.delenv("RSADAPT_STRICT_PLUGINS", raising=False)

    class Typo:
        @rsadapt.hookimpl
        def rsadapt_register_modles(self, registry):  # misspelt hook
            pass

    host = PluginHost()
    with pytest.warns(RuntimeWarning, match="rsadapt_register_modles"):
        info = host.register_plugin(Typo(), "typo")
    assert info.status == "failed"


def test_unknown_model_error_is_one_line():
    with pytest.raises(RegistryError) as exc:
        rsadapt.create_model("no_such_network")
    assert "no_such_network" in str(exc.value) and "\n" not in str(exc.value)


def test_lazy_factory_is_not_imported_when_listing():
    host = PluginHost()
    host.models.register("lazy_net", "module_that_does_not_exist:factory")
    assert host.models.names() == ["lazy_net"]
    with pytest.raises(RegistryError, match="module_that_does_not_exist"):
        host.models.get("lazy_net").build_factory()
