"""rsadapt plugin: PASMNet (Wang et al., TPAMI 2020), cascaded parallax attention with signed bands."""
from rsadapt import Capabilities, hookimpl

__version__ = "0.1.0"

# Outputs [stage1 (1/16), stage2 (1/8), stage3 (1/4), final]: the authors weight the per-stage PAM
# terms 0.2 / 0.3 / 0.5 and the final disparity 1.0.
LOSS_WEIGHTS = (0.2, 0.3, 0.5, 1.0)
# Inputs are padded to 16 (the stages are 1/16, 1/8, 1/4); ranges need no rounding: each stage's
# band is rounded outward internally (see rsadapt_pasmnet.attention.stage_band).
CAPABILITIES = Capabilities(signed_range=True, divisor=16, range_divisor=1, band_counts=None,
                            default_range=(-64, 64), first_conv="hourglass.E0.body.0.0.weight")

VARIANTS = {
    "pasmnet": ("PASMNet, faithful (7.82 M params; authors' checkpoints load strictly)", {}),
    "pasmnet_lite": ("PASMNet at 1/4 width, trainable on 2 CPU cores", {"channels": (8, 16, 24, 32, 40)}),
    "pasmnet_tiny": ("PASMNet, tiny (tests)", {"channels": (4, 8, 8, 16, 16)}),
}


@hookimpl
def rsadapt_register_models(registry):
    registry.register_variants("rsadapt_pasmnet.model:PASMNet", VARIANTS, capabilities=CAPABILITIES,
                               loss_weights=LOSS_WEIGHTS)
