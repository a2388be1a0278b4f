"""Procedural satellite stereo: a DSM with terrain, buildings, trees and roads, its lit orthophoto,
and two affine views rendered into an epipolar pair with exact signed left/right disparities and
occlusion masks. Region presets (city style) and sensor presets (imaging chain) are the two domain
axes; see docs/data.md."""
from .generator import Realism, SynthPair, generate_pair, pick_region_sensor
from .presets import REGIONS, SENSORS, RegionPreset, SensorPreset

__all__ = ["generate_pair", "pick_region_sensor", "Realism", "SynthPair", "REGIONS", "SENSORS",
           "RegionPreset", "SensorPreset"]
