"""A complete third-party rsadapt plugin in one file (see docs/plugins.md).

Install it by declaring an entry point in your own package's pyproject.toml:

    [project.entry-points.rsadapt]
    example = "rsadapt_example_net"

rsadapt then lists ``example_corr`` in ``rsadapt models`` and every verb (train, eval, predict,
convert) can use it — no change to rsadapt itself.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from rsadapt import Capabilities, ScalePrediction, StereoOutput, hookimpl
from rsadapt.nn import crop_to, pad_to_divisor


class ExampleCorrNet(nn.Module):
    """Features at 1/2 resolution, a correlation volume over the signed range, soft-argmin."""

    def __init__(self, disp_range=(-32, 32), in_chans=3, width=16):
        super().__init__()
        self.disp_range, self.in_chans = tuple(disp_range), in_chans
        self.features = nn.Sequential(
            nn.Conv2d(in_chans, width, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(width, width, 3, padding=1),
        )
        self.aggregate = nn.Conv2d(1, 1, (3, 3), padding=1)

    def forward(self, left, right):
        # rsadapt has checked the pair (B×C×H×W, one shape, in_chans bands) before forward runs
        h, w = left.shape[-2:]
        left, right = pad_to_divisor(left, right, 2)
        fl, fr = self.features(left), self.features(right)
        dmin, dmax = self.disp_range[0] // 2, -(-self.disp_range[1] // 2)
        candidates = torch.arange(dmin, dmax, device=left.device, dtype=left.dtype)
        # the left pixel x matches the right pixel x - d: shift the right features by +d
        span = max(abs(dmin), abs(dmax))
        padded = F.pad(fr, (span, span))
        cols = torch.arange(fl.shape[-1], device=left.device)
        index = (cols[None, :] - candidates.long()[:, None] + span)  # D × W
        shifted = padded[..., index]  # B × C × H × D × W
        cost = (fl.unsqueeze(3) * shifted).mean(1)  # B × H × D × W
        cost = cost.permute(0, 2, 1, 3)  # B × D × H × W
        b, d, hh, ww = cost.shape
        cost = self.aggregate(cost.reshape(b * d, 1, hh, ww)).reshape(b, d, hh, ww)
        prob = torch.softmax(cost, dim=1)
        disp_half = (prob * candidates.view(1, -1, 1, 1)).sum(1, keepdim=True) * 2.0
        disp = F.interpolate(disp_half, scale_factor=2, mode="bilinear", align_corners=False)
        disp = crop_to(disp, h, w)
        return StereoOutput(disp, [ScalePrediction(crop_to(disp_half, h, w, 2), 2, "half"),
                                   ScalePrediction(disp, 1, "final")])


# The glue: one hook. The class itself is the factory (a "module:Class" string would import it only when
# a model is built); several variants would go through registry.register_variants (docs/plugins.md).
@hookimpl
def rsadapt_register_models(registry):
    registry.register(
        "example_corr", ExampleCorrNet,
        capabilities=Capabilities(signed_range=True, divisor=2, range_divisor=2, default_range=(-32, 32),
                                  first_conv="features.0.weight"),
        description="docs example: correlation + soft-argmin", loss_weights=(0.5, 1.0),
    )
