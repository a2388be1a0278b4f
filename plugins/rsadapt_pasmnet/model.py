"""PASMNet (Wang et al., "Parallax Attention for Unsupervised Stereo Correspondence Learning",
TPAMI 2020) for signed satellite disparity ranges.

Pipeline: a shared hourglass feature net (c0…c4 = 32/64/96/128/160 ch at 1/2…1/32); a cascaded
parallax-attention module, 3 stages (1/16, 1/8, 1/4) × 4 parallax-attention blocks, whose B×H×W×W
costs are upsampled ×2 (trilinear) between stages; per-stage attention maps restricted to the signed
band [dmin, dmax) (see ``attention.py`` for the exact per-stage band); the disparity regressed as the
expected x − x' of the finest (1/4) left attention, invalid pixels filled from their neighbours; and
an hourglass refinement to full resolution fusing (1 − conf)·initial + conf·refined.

Inputs are normalised B×C×H×W tensors of any size; they are padded (replicate, bottom/right) to a
multiple of 16 and the outputs cropped back.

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

from collections.abc import Mapping

import torch
import torch.nn as nn
import torch.nn.functional as F

from rsadapt import ScalePrediction, StereoOutput
from rsadapt.errors import RsadaptError

from .attention import stage_band, stage_outputs
from .blocks import CascadedPAM, Hourglass, Refinement

DIVISOR = 16
STAGE_SCALES = (16, 8, 4)
DEFAULT_CHANNELS = (32, 64, 96, 128, 160)


def check_disp_range(disp_range) -> tuple[int, int] | None:
    if disp_range is None:
        return None
    try:
        dmin, dmax = (float(v) for v in disp_range)
    except (TypeError, ValueError):
        raise RsadaptError(f"pasmnet: disp_range must be (dmin, dmax) or None, got {disp_range!r}") from None
    if not (dmin.is_integer() and dmax.is_integer()):
        raise RsadaptError(f"pasmnet: disp_range bounds must be whole pixels, got {disp_range!r}")
    if dmin >= dmax:
        raise RsadaptError(f"pasmnet: disp_range must have dmin < dmax (half-open [dmin, dmax)), got {disp_range!r}")
    return int(dmin), int(dmax)


class PASMNet(nn.Module):
    """Cascaded parallax-attention stereo network; see the module docstring for the outputs."""

    def __init__(self, disp_range=None, in_chans: int = 3, channels: tuple[int, ...] = DEFAULT_CHANNELS,
                 valid_closing: bool = True) -> None:
        super().__init__()
        if not isinstance(in_chans, int) or isinstance(in_chans, bool) or in_chans < 1:
            raise RsadaptError(f"pasmnet: in_chans must be a positive integer, got {in_chans!r}")
        channels = tuple(int(c) for c in channels)
        if len(channels) != 5 or min(channels) < 2:
            raise RsadaptError(f"pasmnet: channels must be 5 widths ≥ 2 (1/2 … 1/32), got {channels!r}")
        if not isinstance(valid_closing, bool):
            raise RsadaptError(f"pasmnet: valid_closing must be true or false, got {valid_closing!r}")
        self.disp_range = check_disp_range(disp_range)
        self.valid_closing = valid_closing
        self.in_chans = in_chans
        self.first_conv = FIRST_CONV_KEY  # the one weight `rsadapt convert` may refit to another band count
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
        if left.dim() != 4 or left.shape != right.shape or left.shape[1] != self.in_chans:
            raise RsadaptError(f"pasmnet: expected left/right B×{self.in_chans}×H×W of equal shape, "
                               f"got {tuple(left.shape)} and {tuple(right.shape)}")
        h, w = left.shape[-2:]
        left = left.contiguous(memory_format=torch.channels_last)
        right = right.contiguous(memory_format=torch.channels_last)
        pad = (0, (-w) % DIVISOR, 0, (-h) % DIVISOR)
        if any(pad):
            left, right = F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate")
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
        disp, confidence = disp[..., :h, :w], confidence[..., :h, :w]
        if not train:
            return StereoOutput(disp, [], {"confidence": confidence})
        multiscale = [ScalePrediction(_crop(st[0], h, w, s) * s, s, f"stage{i + 1}")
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


def _crop(x: torch.Tensor, h: int, w: int, scale: int) -> torch.Tensor:
    """Crop a 1/scale map of the padded input to ceil(H/scale)×ceil(W/scale)."""
    return x[..., : -(-h // scale), : -(-w // scale)]


def adapt_input_conv(weight: torch.Tensor, in_chans: int) -> torch.Tensor:
    """Turn a first-conv weight O×I×k×k into O×in_chans×k×k: summed over bands for one band (a gray
    image equal to every band of an RGB one gives the same response); otherwise tiled and rescaled by
    I/in_chans (as timm's ``adapt_input_conv``), which preserves the response to equal bands exactly
    when in_chans is a multiple of I and approximately otherwise."""
    cout, cin, kh, kw = weight.shape
    if in_chans == cin:
        return weight
    if in_chans == 1:
        return weight.sum(1, keepdim=True)
    reps = -(-in_chans // cin)
    return weight.repeat(1, reps, 1, 1)[:, :in_chans] * (cin / in_chans)


FIRST_CONV_KEY = "hourglass.E0.body.0.0.weight"


def load_state_dict_adapting(model: PASMNet, state_dict: Mapping[str, torch.Tensor], strict: bool = True):
    """Load a (possibly authors') state_dict: drops DataParallel ``module.`` prefixes and adapts the
    first conv to ``model.in_chans`` (e.g. 3-band weights into a 1-band model)."""
    sd = {k[7:] if k.startswith("module.") else k: v for k, v in state_dict.items()}
    if FIRST_CONV_KEY not in sd:
        raise RsadaptError(f"pasmnet: state_dict has no {FIRST_CONV_KEY!r}; not a PASMNet checkpoint")
    sd[FIRST_CONV_KEY] = adapt_input_conv(sd[FIRST_CONV_KEY], model.in_chans)
    try:
        return model.load_state_dict(sd, strict=strict)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()
        raise RsadaptError(f"pasmnet: state_dict does not match: {' '.join(first[:2])[:300]}") from None


def _create(disp_range, in_chans, channels, **kwargs) -> PASMNet:
    valid_closing = kwargs.pop("valid_closing", True)
    if kwargs:
        raise RsadaptError(f"pasmnet: unknown argument(s) {', '.join(sorted(kwargs))}; known: channels, valid_closing")
    return PASMNet(disp_range=disp_range, in_chans=in_chans, channels=channels, valid_closing=valid_closing)


def pasmnet(disp_range=None, in_chans: int = 3, **kwargs) -> PASMNet:
    """PASMNet at the authors' width (7,818,432 parameters for 3 bands)."""
    return _create(disp_range, in_chans, kwargs.pop("channels", DEFAULT_CHANNELS), **kwargs)


def pasmnet_lite(disp_range=None, in_chans: int = 3, **kwargs) -> PASMNet:
    """PASMNet at ¼ width (8/16/24/32/40 ch), trainable on 2 CPU cores."""
    return _create(disp_range, in_chans, kwargs.pop("channels", (8, 16, 24, 32, 40)), **kwargs)


def pasmnet_tiny(disp_range=None, in_chans: int = 3, **kwargs) -> PASMNet:
    """Tiny PASMNet for tests (4/8/8/16/16 ch)."""
    return _create(disp_range, in_chans, kwargs.pop("channels", (4, 8, 8, 16, 16)), **kwargs)
