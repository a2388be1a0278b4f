"""PASMNet (Wang et al., "Parallax Attention for Unsupervised Stereo Correspondence Learning",
TPAMI 2020) for signed satellite disparity ranges.

Pipeline: a shared hourglass feature net (c0…c4 = 32/64/96/128/160 ch at 1/2…1/32); a cascaded
parallax-attention module, 3 stages (1/16, 1/8, 1/4) × 4 parallax-attention blocks, whose B×H×W×W
costs are upsampled ×2 (trilinear) between stages; per-stage attention maps restricted to the signed
band [dmin, dmax) (see ``attention.py`` for the exact per-stage band); the disparity regressed as the
expected x − x' of the finest (1/4) left attention, invalid pixels filled from their neighbours; and
an hourglass refinement to full resolution fusing (1 − conf)·initial + conf·refined.

Inputs are normalised B×C×H×W tensors of any size (rsadapt checks the pair before ``forward`` runs);
they are padded (replicate, bottom/right) to a multiple of 16 and the outputs cropped back. The variants
are settings of :class:`PASMNet` registered in the package's ``__init__``; weights for another band count
are refitted on load at the declared ``CAPABILITIES.first_conv``.

Train-mode ``StereoOutput``:

- ``disparity``: B×1×H×W final (refined) disparity, full-resolution px.
- ``multiscale`` (coarse → fine, the order of the registered ``loss_weights`` (0.2, 0.3, 0.5, 1.0)):
  ``ScalePrediction(disp, 16, "stage1")`` B×1×H/16×W/16, ``(…, 8, "stage2")``, ``(…, 4, "stage3")``,
  ``(final, 1, "final")`` — all values in full-resolution px (stage disparities × scale).
- ``extras`` (lists indexed by stage: [1/16, 1/8, 1/4]; h_s = H_pad/s, w_s = W_pad/s where H_pad,
  W_pad are the padded sizes in ``extras["padded_size"]``; images for the PAM losses must be padded the
  same way, replicate on the bottom/right, and resized to h_s×w_s):

  - ``"att"``: list of ``(att_left_to_right, att_right_to_left)``, each B×h_s×w_s×w_s.
    ``att_left_to_right[b, y, x, x']``: attention of LEFT pixel (y, x) over RIGHT pixels (y, x');
    rows sum to 1 (or 0 where the band holds no pixel of the image); zero where x − x' ∉ band.
    Left image reconstructed from the right one: ``left_rec = att_left_to_right @ right`` per row
    (the original's ``att_right2left``). ``att_right_to_left[b, y, x', x]``: RIGHT pixel x' over LEFT
    pixels x, zero where x − x' ∉ band (the original's ``att_left2right``).
  - ``"att_cycle"``: list of ``(cycle_left, cycle_right)``, B×h_s×w_s×w_s: ``cycle_left =
    att_left_to_right @ att_right_to_left`` (left → right → left, ≈ identity on valid left pixels),
    ``cycle_right = att_right_to_left @ att_left_to_right``.
  - ``"valid_mask"``: list of ``(valid_left, valid_right)``, B×1×h_s×w_s float {0, 1}, detached:
    a pixel is valid where the attention it receives from the other view exceeds 0.1 (then closed).
  - ``"confidence"``: B×1×H×W refinement confidence; ``"padded_size"``: (H_pad, W_pad);
    ``"bands"``: per-stage candidate bands [lo, hi) in stage px (``None`` = unlimited).

Eval mode: ``disparity`` B×1×H×W (full-resolution px), ``multiscale`` empty, ``extras`` holds only
``"confidence"`` (B×1×H×W); only the 1/4 stage's attention is turned into a disparity.

Differences from the original, all for signed satellite use: the attention band replaces the d ≥ 0
triangle (per-stage band in ``attention.stage_band``; ``(0, D)``, D a multiple of 16, is its
``max_disp=D`` and ``(0, W)`` its ``max_disp=0``); the refinement residual is clamped at ``dmin``
instead of 0 (no upper clamp, as theirs); the connected-component clean-up of the validity masks is
omitted (see ``attention``); inputs of any size are padded to 16 (the original needs multiples of 32).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError
from rsadapt.nn import crop_to, pad_to_divisor
from rsadapt.nn import check_disp_range as _check_range

from . import CAPABILITIES
from .attention import stage_band, stage_outputs
from .blocks import CascadedPAM, Hourglass, Refinement

DIVISOR = CAPABILITIES.divisor
STAGE_SCALES = (16, 8, 4)
DEFAULT_CHANNELS = (32, 64, 96, 128, 160)


def check_disp_range(disp_range) -> tuple[int, int] | None:
    """``None`` (an unlimited band, the original's ``max_disp=0``) or a whole-pixel ``(dmin, dmax)``."""
    return None if disp_range is None else _check_range(disp_range, "pasmnet: disp_range")


class PASMNet(nn.Module):
    """Cascaded parallax-attention stereo network; see the module docstring for the outputs."""

    def __init__(self, disp_range=None, in_chans: int = 3, channels: tuple[int, ...] = DEFAULT_CHANNELS,
                 valid_closing: bool = True) -> None:
        super().__init__()
        channels = tuple(int(c) for c in channels)
        if len(channels) != 5 or min(channels) < 2:
            raise RsadaptError(f"pasmnet: channels must be 5 widths ≥ 2 (1/2 … 1/32), got {channels!r}")
        if not isinstance(valid_closing, bool):
            raise RsadaptError(f"pasmnet: valid_closing must be true or false, got {valid_closing!r}")
        self.disp_range = check_disp_range(disp_range)
        self.valid_closing = valid_closing
        self.in_chans = in_chans
        self.channels = channels
        c0, c1, c2, c3, c4 = channels
        self.hourglass = Hourglass(channels, in_chans)
        self.cas_pam = CascadedPAM((c3, c2, c1))
        self.refine = Refinement((c1, c2, c3, c4, c4, c3, c2, c1, c0, max(c0 // 2, 2)))
        # oneDNN convolutions run several times faster on channels-last tensors with channels-last
        # weights on CPU (≈2× for the whole network here); the state_dict stays contiguous.
        self.to(memory_format=torch.channels_last)
        self.register_state_dict_post_hook(_contiguous_state_dict)

    def _features(self, left: torch.Tensor, right: torch.Tensor):
        if self.training:  # per view: BatchNorm batch statistics must not mix the views
            (l1, l2, l3), left_e1 = self.hourglass(left)
            (r1, r2, r3), _ = self.hourglass(right)
            return [torch.cat(p, 0) for p in ((l1, r1), (l2, r2), (l3, r3))], left_e1
        (s1, s2, s3), e1 = self.hourglass(torch.cat((left, right), 0))
        return [s1, s2, s3], e1[: left.shape[0]]

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> StereoOutput:
        h, w = left.shape[-2:]
        left = left.contiguous(memory_format=torch.channels_last)
        right = right.contiguous(memory_format=torch.channels_last)
        left, right = pad_to_divisor(left, right, DIVISOR)
        features, fea_refine = self._features(left, right)
        costs = self.cas_pam(features)
        bands = [stage_band(self.disp_range, s) for s in STAGE_SCALES]
        train = self.training
        if train:
            stages = [stage_outputs(c, b, full=True, closing=self.valid_closing) for c, b in zip(costs, bands)]
            disp_quarter = stages[-1][0]
        else:
            disp_quarter = stage_outputs(costs[-1], bands[-1], full=False, closing=self.valid_closing)
        disp, confidence = self.refine(fea_refine, disp_quarter, self.disp_range)
        disp, confidence = crop_to(disp, h, w), crop_to(confidence, h, w)
        if not train:
            return StereoOutput(disp, [], {"confidence": confidence})
        multiscale = [ScalePrediction(crop_to(st[0], h, w, s) * s, s, f"stage{i + 1}")
                      for i, (st, s) in enumerate(zip(stages, STAGE_SCALES))]
        multiscale.append(ScalePrediction(disp, 1, "final"))
        extras = {"att": [st[1] for st in stages], "att_cycle": [st[2] for st in stages],
                  "valid_mask": [st[3] for st in stages], "confidence": confidence,
                  "padded_size": (left.shape[-2], left.shape[-1]), "bands": bands}
        return StereoOutput(disp, multiscale, extras)


def _contiguous_state_dict(module, state_dict, prefix, local_metadata) -> None:
    for key, value in state_dict.items():
        if not value.is_contiguous():
            state_dict[key] = value.contiguous()
