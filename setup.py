"""Build hook only (the project is declared in pyproject.toml): ship the model zoo inside the wheel.

``build_py`` copies every ``zoo/<arch.tag>/`` (its ``card.json`` and the weights file the card names) and
``zoo/recipes/*.json`` into ``rsadapt/_zoo/`` of the build, where :func:`rsadapt.zoo.builtin_zoo_dir`
finds them with ``importlib.resources``. An editable install keeps reading the checkout's ``zoo/``.
"""
import json
import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
ZOO = ROOT / "zoo"
TARGET = ("rsadapt", "_zoo")


def zoo_files() -> list[Path]:
    """The zoo files a wheel ships, relative to ``zoo/`` (whatever tag folders exist at build time)."""
    files: list[Path] = []
    if not ZOO.is_dir():
        return files
    for child in sorted(ZOO.iterdir()):
        card = child / "card.json"
        if child.is_dir() and "." in child.name and card.is_file():
            weights = json.loads(card.read_text(encoding="utf-8")).get("weights", {}).get("file") or "model.safetensors"
            files.append(card.relative_to(ZOO))
            for name in dict.fromkeys([weights, "model.safetensors"]):
                if (child / name).is_file():
                    files.append((child / name).relative_to(ZOO))
    recipes = ZOO / "recipes"
    if recipes.is_dir():
        files += [p.relative_to(ZOO) for p in sorted(recipes.glob("*.json"))]
    return files


class BuildPyWithZoo(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return  # the editable install reads the checkout's zoo/ directly
        dest = Path(self.build_lib, *TARGET)
        if dest.exists():
            shutil.rmtree(dest)  # no stale models from an earlier build
        for rel in zoo_files():
            out = dest / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(ZOO / rel, out)

    def get_outputs(self, include_bytecode=1):
        outputs = list(super().get_outputs(include_bytecode))
        if not getattr(self, "editable_mode", False):
            outputs += [str(Path(self.build_lib, *TARGET, rel)) for rel in zoo_files()]
        return outputs


setup(cmdclass={"build_py": BuildPyWithZoo})
