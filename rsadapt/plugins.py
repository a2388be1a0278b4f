"""Plugin manager: every network and dataset kind (built-in or third-party) arrives through the
``rsadapt`` entry-point group. Each entry point is loaded on its own; a broken one is reported and
the others still load (``RSADAPT_STRICT_PLUGINS=1`` makes it an error)."""
from __future__ import annotations

import importlib
import importlib.metadata as md
import os
import threading
import warnings
from dataclasses import asdict, dataclass
from typing import Any

import pluggy

from . import hookspecs
from .errors import PluginError, RsadaptError
from .registry import DatasetRegistry, ModelRegistry, ScopedRegistry

ENTRY_POINT_GROUP = "rsadapt"


@dataclass
class PluginInfo:
    name: str
    version: str
    module: str
    status: str  # "loaded" | "failed"
    error: str = ""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _dist_name(ep) -> str:
    dist = getattr(ep, "dist", None)
    try:
        name = getattr(dist, "name", None) or (dist.metadata["Name"] if dist is not None else "")
    except Exception:  # noqa: BLE001 - broken metadata: an unnamed third-party package
        name = ""
    return str(name or "").lower().replace("_", "-")


def _is_builtin(ep) -> bool:
    """An entry point of the rsadapt distribution itself (the built-in plugins)."""
    return _dist_name(ep) == "rsadapt"


def _env_flag(name: str) -> bool:
    return os.environ.get(name, "").strip().lower() in {"1", "true", "yes", "on"}


class PluginHost:
    def __init__(self) -> None:
        self.pm = pluggy.PluginManager("rsadapt")
        self.pm.add_hookspecs(hookspecs)
        self.models = ModelRegistry()
        self.datasets = DatasetRegistry()
        self.plugins: list[PluginInfo] = []

    # -- loading -------------------------------------------------------------------------------
    def load_entry_points(self) -> None:
        if _env_flag("RSADAPT_DISABLE_PLUGIN_AUTOLOAD"):
            return
        seen: dict[str, str] = {}
        # rsadapt's own plugins first: a third-party plugin can never take a built-in name (the first
        # registration keeps a name, a later duplicate fails naming both plugins)
        for ep in sorted(md.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: (not _is_builtin(e), e.name)):
            dist = getattr(ep, "dist", None)
            version = getattr(dist, "version", "") or ""
            dist_name = _dist_name(ep)
            if ep.name in seen:
                if seen[ep.name] != dist_name:  # another package reusing a plugin name: it does not get it
                    self._fail(ep.name, version, ep.value, f"plugin name {ep.name!r} of package {dist_name!r} is "
                               f"already taken by package {seen[ep.name]!r}")
                continue  # else the same distribution visible twice on sys.path
            seen[ep.name] = dist_name
            try:
                module = ep.load()
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - any import failure (SystemExit too) is reported
                self._fail(ep.name, version, ep.value, f"import failed: {type(exc).__name__}: {_one_line(exc)}")
                continue
            self.register_plugin(module, ep.name, version=version, module_name=ep.value)

    def register_plugin(self, plugin: Any, name: str, *, version: str = "", module_name: str = "") -> PluginInfo | None:
        """Register one plugin object and run its registration hooks, isolated from the others."""
        module_name = module_name or getattr(plugin, "__name__", type(plugin).__name__)
        version = version or str(getattr(plugin, "__version__", ""))
        if any(info.name == name and info.status == "loaded" for info in self.plugins):
            return self._fail(name, version, module_name, f"plugin name {name!r} is already taken by a loaded plugin")
        try:
            self.pm.register(plugin, name=name)
            self.pm.check_pending()
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001
            if self.pm.is_registered(plugin):
                self.pm.unregister(plugin)
            return self._fail(name, version, module_name, f"invalid hooks: {_one_line(exc)}")
        try:
            for hook, registry in ((self.pm.hook.rsadapt_register_models, self.models),
                                   (self.pm.hook.rsadapt_register_datasets, self.datasets)):
                for impl in hook.get_hookimpls():
                    if impl.plugin is plugin:
                        impl.function(registry=ScopedRegistry(registry, name))
        except KeyboardInterrupt:
            raise
        except BaseException as exc:  # noqa: BLE001 - SystemExit from a hook is a failed plugin, not an exit
            self.models.remove_plugin(name)
            self.datasets.remove_plugin(name)
            self.pm.unregister(plugin)
            reason = _one_line(exc) if isinstance(exc, Exception) else f"{type(exc).__name__}: {_one_line(exc)}"
            return self._fail(name, version, module_name, f"registration failed: {reason}")
        info = PluginInfo(name, version, module_name, "loaded")
        self.plugins.append(info)
        return info

    def _fail(self, name: str, version: str, module: str, error: str) -> PluginInfo:
        info = PluginInfo(name, version, module, "failed", error)
        self.plugins.append(info)
        message = f"rsadapt plugin {name!r} ({module}) {error}"
        if _env_flag("RSADAPT_STRICT_PLUGINS"):
            raise PluginError(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)
        return info


_host: PluginHost | None = None
_lock = threading.Lock()


def get_host() -> PluginHost:
    """The process-wide plugin host, loaded on first use."""
    global _host
    with _lock:
        if _host is None:
            host = PluginHost()
            host.load_entry_points()
            _host = host
        return _host


def reload_plugins() -> PluginHost:
    """Forget every registration and load the entry points again (tests, after installing a plugin)."""
    global _host
    with _lock:
        _host = None
    importlib.invalidate_caches()  # see distributions installed since the last scan
    return get_host()


def register_plugin(plugin: Any, name: str | None = None) -> PluginInfo | None:
    """Register a plugin object (module or instance with hookimpls) from Python code."""
    return get_host().register_plugin(plugin, name or getattr(plugin, "__name__", repr(plugin)))


def list_plugins() -> list[PluginInfo]:
    return list(get_host().plugins)


__all__ = ["PluginHost", "PluginInfo", "get_host", "reload_plugins", "register_plugin", "list_plugins",
           "RsadaptError", "ENTRY_POINT_GROUP"]
