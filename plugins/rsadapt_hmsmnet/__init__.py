"""rsadapt plugin: HMSMNet (He et al., 2022), a signed-range multi-scale satellite stereo network."""
from rsadapt import Capabilities, hookimpl

__version__ = "0.1.0"

# Outputs [1/16, 1/8, 1/4, refined]; the authors weight them 0.5, 0.7, 1.0, 0.6.
LOSS_WEIGHTS = (0.5, 0.7, 1.0, 0.6)
# Ranges are rounded outward to multiples of 16 (one candidate at the coarsest scale);
# [-64, 64) covers the US3D / GaoFen-7 tiles with margin.
CAPABILITIES = Capabilities(signed_range=True, divisor=16, range_divisor=16, band_counts=None,
                            default_range=(-64, 64))

_VARIANTS = {
    "hmsmnet": "HMSMNet, faithful (1.31 M params for RGB)",
    "hmsmnet_lite": "HMSMNet at half width (~0.33 M), trainable on 2 CPU cores",
    "hmsmnet_tiny": "HMSMNet, tiny (tests)",
}


@hookimpl
def rsadapt_register_models(registry):
    for name, description in _VARIANTS.items():
        registry.register(name, f"rsadapt_hmsmnet.model:{name}", capabilities=CAPABILITIES,
                          description=description, family="hmsmnet", loss_weights=LOSS_WEIGHTS)
