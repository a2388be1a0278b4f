"""rsadapt as a CNES CARS dense-matching method (docs/cars.md).

``pip install rsadapt[cars]`` puts :mod:`rsadapt_cars.plugin` in CARS's ``cars.plugins`` entry-point group
(``import cars`` imports it, which registers :class:`rsadapt_cars.method.RsadaptMethod`); a CARS configuration
then picks it with::

    surface_modeling: {applications: {all: {dense_matching: {method: rsadapt, model: hmsmnet_lite.us3d}}}}

Importing this package imports neither CARS nor torch: :mod:`.options` (the method's configuration) and
:mod:`.matching` (what is done to one epipolar tile) are plain Python / numpy, :mod:`.runtime` holds the
one model a process loads, and only :mod:`.method` (the CARS class) imports CARS.
"""
from __future__ import annotations

__version__ = "0.1.0"

METHOD_NAME = "rsadapt"

__all__ = ["__version__", "METHOD_NAME"]
