"""Old name of :mod:`rsadapt.data.openers_classic`."""
from .openers_classic import open_kitti, open_middlebury, open_sceneflow  # noqa: F401
