"""The network toolkit plugins build on (timm's ``_builder`` / ``adapt_input_conv`` in spirit): input
checks, pad-to-divisor and crop, band-count refits of the declared input convs, checkpoint unwrapping, and conv rewrites that compute the same sums faster on CPU.

A plugin declares what its network needs in :class:`rsadapt.Capabilities` (divisor, range rounding,
``first_conv``) and calls these helpers; the registry's builder (:mod:`rsadapt.build`) applies the
band refit on load to every network it builds.
"""
from ..checks import check_disp_range, check_in_chans, check_stereo_pair, round_disp_range
from ..registry import InputConv
from .conv import single_output_conv3d
from .padding import crop_to, pad_to_divisor
from .weights import (WRAPPER_KEYS, adapt_input_conv, check_state_dict, input_conv_keys, input_convs,
                      load_weights, read_checkpoint, read_safetensors, refit_bands_on_load, refit_input_convs,
                      unwrap_state_dict)

__all__ = ["check_disp_range", "check_in_chans", "check_stereo_pair", "round_disp_range", "InputConv",
           "crop_to", "pad_to_divisor", "WRAPPER_KEYS", "adapt_input_conv", "check_state_dict", "input_conv_keys",
           "input_convs", "load_weights", "read_checkpoint", "read_safetensors", "refit_bands_on_load",
           "refit_input_convs", "single_output_conv3d", "unwrap_state_dict"]
