"""Signed disparity ranges for any network.

``native``: the network was built with the signed range and is run as is.

``shift``: for networks that only know [0, D). With x_right = x_left − d and s = −dmin, both views are
widened by p ≥ s columns on the left (p a multiple of the network's divisor, so every output scale
crops back exactly): L_w = [0]*p ++ L and R_w = [0]*(p − s) ++ R ++ [0]*s, i.e. L_w(x + p) = L(x) and
R_w(v) = R(v − p + s). A left pixel x with disparity d matches R(x − d) = R_w(x + p − (d + s)), so the
network sees d' = d − dmin ∈ [0, dmax − dmin) — with the real right pixels available at every
candidate (a plain shift of R would cut s columns off at the left border). Every output scale k is
cropped by p/k columns and mapped back by d = d' + dmin. The zero fill is the band mean after
normalisation. ``extras`` (attention maps, cost volumes…) stay in the network's widened, shifted
frame, untouched.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..types import ScalePrediction, StereoOutput


class RangeStrategy:
    name = "native"

    def __init__(self, disp_range: tuple[int, int]) -> None:
        self.disp_range = (int(disp_range[0]), int(disp_range[1]))

    @property
    def network_range(self) -> tuple[int, int]:
        """The range the wrapped network is built for."""
        return self.disp_range

    def prepare(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The (normalised) views as the network must see them."""
        return left, right

    def restore(self, out: StereoOutput, width: int) -> StereoOutput:
        """The network's output in the true range and the caller's frame (``width`` columns)."""
        return out


class NativeRange(RangeStrategy):
    name = "native"


class ShiftRange(RangeStrategy):
    name = "shift"

    def __init__(self, disp_range: tuple[int, int], align: int = 1) -> None:
        super().__init__(disp_range)
        self.align = max(int(align), 1)

    @property
    def pad(self) -> int:
        """Columns added on the left of both views: the shift rounded up to the alignment."""
        return -(-max(self.shift, 0) // self.align) * self.align

    @property
    def shift(self) -> int:
        return -self.disp_range[0]

    @property
    def network_range(self) -> tuple[int, int]:
        return (0, self.disp_range[1] - self.disp_range[0])

    def prepare(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p, s = self.pad, self.shift
        # negative pad amounts crop: with s < 0 (forced shift of a positive range) R_w(v) = R(v + s)
        return F.pad(left, (p, 0)), F.pad(right, (p - s, s))

    def restore(self, out: StereoOutput, width: int) -> StereoOutput:
        offset = float(self.disp_range[0])

        def back(disp: torch.Tensor) -> torch.Tensor:
            cols = disp.shape[-1]
            start = round(self.pad * cols / (width + self.pad))
            return disp[..., start:] + offset

        return StereoOutput(
            disparity=back(out.disparity),
            multiscale=[ScalePrediction(back(p.disparity), p.scale, p.name) for p in out.multiscale],
            extras=out.extras,
        )


def shift_columns(image: torch.Tensor, shift: int) -> torch.Tensor:
    """out[..., u] = image[..., u + shift], zero where u + shift falls outside the image."""
    if shift == 0:
        return image
    width = image.shape[-1]
    if abs(shift) >= width:
        return torch.zeros_like(image)
    if shift > 0:
        return F.pad(image[..., shift:], (0, shift))
    return F.pad(image[..., :shift], (-shift, 0))


STRATEGIES = {"native": NativeRange, "shift": ShiftRange}
