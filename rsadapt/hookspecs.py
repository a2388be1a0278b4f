"""Hook specifications of rsadapt. Plugins implement them with ``rsadapt.hookimpl``."""
import pluggy

hookspec = pluggy.HookspecMarker("rsadapt")
hookimpl = pluggy.HookimplMarker("rsadapt")


@hookspec
def rsadapt_register_models(registry):
    """Register network architectures.

    ``registry.register(name, factory, capabilities=..., description=...)`` where ``factory`` is a
    ``"module:function"`` string (imported only when the model is built) or a callable accepting
    ``disp_range=(dmin, dmax)``, ``in_chans=int`` and arch keyword arguments.
    """


@hookspec
def rsadapt_register_datasets(registry):
    """Register dataset kinds usable in spec strings (``kind:location?options``).

    ``registry.register(kind, opener, description=...)`` where ``opener`` is a ``"module:function"``
    string or a callable ``opener(location: str, options: dict[str, str]) -> StereoDataset``.
    """
