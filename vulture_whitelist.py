# Names vulture (`make lint`) cannot see used, each with where it is used. vulture reads this file as code:
# a bare name marks every definition of that name used, `_.name` every attribute of that name.

# Referenced by "module:attr" strings: the dataset kinds (rsadapt/data/plugin.py) and the plugins'
# factories (plugins/rsadapt_*/__init__.py register_variants).
open_whu, open_list, open_folder, open_middlebury, open_sceneflow, open_kitti, open_realtex, open_synth
build, DenseMapNet, DSMNet, GwcTimm, HMSMNet, StereoNet

# Written to files and read back as a whole (dataclasses.asdict): a card field, a checkpoint's early stop.
disparity_convention
best_epoch
_.best_epoch

# Module attributes set for their effect: the CLI's warning printer, Keras' batch-norm momentum.
_.showwarning
_.momentum

# Modules of the authors' CFNet that its forward never calls: kept so that their checkpoints load strictly.
_.combine3
_.redir3

# Public constants for callers outside the package (export formats, the validity bitmask's bit names).
FORMATS
BITS

# Tests: fixtures requested for their effect, the optional dependency pytest.importorskip checks.
example_installed, occluded_output, fresh_host
hypothesis

