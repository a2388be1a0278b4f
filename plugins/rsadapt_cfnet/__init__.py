"""rsadapt plugin: CFNet (Shen et al., CVPR 2021), cascade and fused cost volumes over signed ranges."""
from rsadapt import Capabilities, hookimpl

# The authors' loss weights: stage (fused, cascade 1/4, cascade 1/2) × output within a stage.
STAGE_WEIGHTS = (0.5, 1.0, 2.0)
OUTPUT_WEIGHTS = (0.5, 0.7, 1.0)
LOSS_WEIGHTS = tuple(round(s * o, 4) for s in STAGE_WEIGHTS for o in OUTPUT_WEIGHTS)
# Inputs padded to 32 (five stride-2 levels); the 1/32 fused volume needs whole candidates.
CAPABILITIES = Capabilities(signed_range=True, divisor=32, range_divisor=32, band_counts=None, default_range=(-64, 64),
                            first_conv="feature_extraction.firstconv.0.0.weight")

VARIANTS = {
    "cfnet": ("faithful CFNet (23.05 M params, authors' checkpoints load strictly); signed fused + cascade ranges", {}),
    "cfnet_lite": ("CFNet at 1/4 width, same cascade (1.5 M params): trainable on 2 CPU cores", {"width": 0.25}),
    "cfnet_tiny": ("CFNet at 1/8 width, 6+2 cascade samples: for tests", {"width": 0.125, "samples4": 6, "samples2": 6}),
}


@hookimpl
def rsadapt_register_models(registry):
    registry.register_variants("rsadapt_cfnet.model:build", VARIANTS, capabilities=CAPABILITIES,
                               loss_weights=LOSS_WEIGHTS)
