"""rsadapt plugin: CFNet (Shen et al., CVPR 2021), cascade and fused cost volumes over signed ranges."""
from rsadapt import Capabilities, hookimpl

_LOSS_WEIGHTS = (0.25, 0.35, 0.5, 0.5, 0.7, 1.0, 1.0, 1.4, 2.0)  # = model.LOSS_WEIGHTS (kept import-free)
_CAPS = Capabilities(signed_range=True, divisor=32, range_divisor=32, band_counts=None, default_range=(-64, 64))
_VARIANTS = (
    ("cfnet", "faithful CFNet (23.05 M params, authors' checkpoints load strictly); signed fused + cascade ranges"),
    ("cfnet_lite", "CFNet at 1/4 width, same cascade (1.5 M params): trainable on 2 CPU cores"),
    ("cfnet_tiny", "CFNet at 1/8 width, 6+2 cascade samples: for tests"),
)


@hookimpl
def rsadapt_register_models(registry):
    for name, description in _VARIANTS:
        registry.register(name, f"rsadapt_cfnet.model:{name}", capabilities=_CAPS, description=description,
                          family="cfnet", loss_weights=_LOSS_WEIGHTS)
