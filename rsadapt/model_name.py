"""Model names: the one parser of what ``--model``, ``rsadapt.create_model``, ``rsadapt.predict``, a training
config's ``model.arch`` and the zoo accept.

A name is, in this order:

1. ``local-dir:DIR``: the model folder DIR (``~`` expanded);
2. a path (it holds a path separator: ``runs/x/final``, ``./m``; or it is ``.`` / ``..``): that folder;
3. ``arch.tag``: a zoo tag (the zoo falls back to a folder of that name in the working directory);
4. a bare word: an architecture, or, when it is none of the registered ones and names an existing path,
   a folder of the working directory.

Parsing reads no card and builds nothing; :mod:`rsadapt.resolver` turns a name into a model.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

LOCAL_PREFIX = "local-dir:"


@dataclass(frozen=True)
class ModelName:
    """A parsed model name. ``kind`` is ``"dir"`` (a model folder: ``location`` as written, ``path`` with
    ``~`` expanded; ``explicit`` when named by ``local-dir:``), ``"tag"`` (``arch.tag``) or ``"arch"``
    (a bare word)."""

    text: str
    kind: str
    arch: str = ""
    tag: str = ""
    location: str = ""
    explicit: bool = False

    @property
    def path(self) -> Path | None:
        return Path(self.location).expanduser() if self.kind == "dir" else None


def split_model_name_tag(name: str, no_tag: str = "") -> tuple[str, str]:
    """``"arch.tag"`` → ``("arch", "tag")``; a name without a tag → ``(name, no_tag)``."""
    arch, dot, tag = name.partition(".")
    return arch, (tag if dot else no_tag)


def parse_model_name(name: str | os.PathLike, *, is_architecture: Callable[[str], bool] | None = None) -> ModelName:
    """The :class:`ModelName` of ``name`` (see the module's order). ``is_architecture`` tells a registered
    architecture; without it a bare word is always ``"arch"`` (the zoo's own lookup then decides)."""
    text = os.fspath(name)
    if text.startswith(LOCAL_PREFIX):
        return ModelName(text, "dir", location=text[len(LOCAL_PREFIX):], explicit=True)
    if "/" in text or os.sep in text or text in (os.curdir, os.pardir):
        return ModelName(text, "dir", location=text)
    arch, tag = split_model_name_tag(text)
    if "." in text:
        return ModelName(text, "tag", arch=arch, tag=tag)
    if is_architecture is not None and text and not is_architecture(text) and Path(text).exists():
        return ModelName(text, "dir", location=text)
    return ModelName(text, "arch", arch=text)


def local_dir(path: str | os.PathLike) -> str:
    """The name of the model folder ``path`` (``local-dir:PATH``)."""
    return f"{LOCAL_PREFIX}{os.fspath(path)}"


__all__ = ["LOCAL_PREFIX", "ModelName", "split_model_name_tag", "parse_model_name", "local_dir"]
