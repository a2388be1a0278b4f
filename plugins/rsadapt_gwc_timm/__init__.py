"""rsadapt plugin: gwc_timm, a compact group-wise-correlation network on a timm (or built-in) backbone.

Positive ranges [0, maxdisp) only, on purpose: ``rsadapt.adapt`` makes it signed by shifting the right view.
"""
from rsadapt import Capabilities, hookimpl

__version__ = "0.1.0"

# Train mode returns [stem regression, hourglass regression] (GwcNet-style deep supervision).
LOSS_WEIGHTS = (0.5, 1.0)
CAPABILITIES = Capabilities(signed_range=False, divisor=16, range_divisor=4, band_counts=None,
                            default_range=(0, 64), first_conv="backbone.stem.0.0.weight")  # built-in backbone

_BUILTIN = "basic"
VARIANTS = {
    "gwc_timm": ("GwcNet-style net on a timm features_only backbone (resnet18; built-in one without timm; "
                 "the card records the one used)", {}),
    "gwc_timm_lite": ("gwc_timm with the built-in backbone at ~1/4 width, trainable on 2 CPU cores",
                      {"backbone": _BUILTIN, "backbone_width": 16, "feature_ch": 48, "groups": 12, "volume_ch": 16}),
    "gwc_timm_tiny": ("gwc_timm, tiny built-in backbone (tests)",
                      {"backbone": _BUILTIN, "backbone_width": 8, "feature_ch": 16, "groups": 4, "volume_ch": 8}),
}


@hookimpl
def rsadapt_register_models(registry):
    registry.register_variants("rsadapt_gwc_timm.model:GwcTimm", VARIANTS, capabilities=CAPABILITIES,
                               loss_weights=LOSS_WEIGHTS)
