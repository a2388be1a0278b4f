"""Built-in dataset kinds, registered through the same hook as third-party ones."""
from ..hookspecs import hookimpl

BUILTIN_KINDS = {
    "us3d": ("rsadapt.data.openers:open_us3d",
             "US3D / DFC2019 track 2 tiles matched by name anywhere under PATH (nodata -999; ?bands=msi)"),
    "whu": ("rsadapt.data.openers:open_whu", "WHU-Stereo (GaoFen-7): PATH[:train|val|test]"),
    "list": ("rsadapt.data.openers:open_list", "text file of 'left right [disp]' lines relative to it"),
    "folder": ("rsadapt.data.openers:open_folder", "left/, right/, optional disp/ paired by sorted name"),
    "middlebury": ("rsadapt.data.openers_classic:open_middlebury",
                   "Middlebury 2014 scenes (im0/im1/disp0.pfm) or *_LEFT/_RIGHT/_LEFT_GT files"),
    "sceneflow": ("rsadapt.data.openers_classic:open_sceneflow", "SceneFlow frames_cleanpass + disparity PFM"),
    "kitti": ("rsadapt.data.openers_classic:open_kitti", "KITTI 2012/2015 PNG disparities (d*256, 0 = none)"),
    "synth": ("rsadapt.data.synth.dataset:open_synth",
              "procedural satellite stereo: REGION[+SENSOR]|mixed[:N][:seed] (see `rsadapt synth`)"),
    "realtex": ("rsadapt.data.realtex:open_realtex",
                "real images warped by signed height fields, exact ground truth: PATH[:N][:seed]"),
}


@hookimpl
def rsadapt_register_datasets(registry):
    for kind, (opener, description) in BUILTIN_KINDS.items():
        registry.register(kind, opener, description=description)
