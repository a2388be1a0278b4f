"""A third-party plugin as pip would install it: a module and its dist-info with an `rsadapt` entry point."""
from __future__ import annotations

from pathlib import Path


def plugin_site(tmp_path: Path, module: str, entry: str, source: str) -> Path:
    """A folder to put on sys.path holding ``module.py`` (``source``) and ``module-1.0.dist-info``."""
    site = tmp_path / f"site_{module}"
    site.mkdir()
    (site / f"{module}.py").write_text(source)
    info = site / f"{module}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[rsadapt]\n{entry} = {module}\n")
    return site
