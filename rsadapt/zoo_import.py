"""``rsadapt zoo import TAG --src FILE``: a known published model (:mod:`rsadapt.zoo_sources`) from the
user's own copy of the authors' file into the user zoo.

The file's sha256 must be the one the registry knows (a different file with the right name is refused),
it is converted strictly (:func:`rsadapt.convert.convert_checkpoint`: every weight mapped once, shapes
checked) into a temporary folder beside the target, and only a complete, verified model is renamed
into place; an existing tag is kept unless ``force``. The card records the source, sha256, paper and
that the weights are not redistributed.
"""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

from .errors import RsadaptError
from .model_name import split_model_name_tag
from .zoo_publish import install
from .zoo_sources import KnownSource, known_source


def _stats_for(source: KnownSource):
    from .adapter import Stats

    norm = source.normalization
    if norm.get("mode") != "dataset":
        return None, norm.get("mode", "image")
    n = source.in_chans
    return Stats(bands=n, mean=list(norm["mean"][:n]), std=list(norm["std"][:n]), count=[0] * n,
                 bit_depth=source.bit_depth, source=f"the authors' normalisation ({source.repository})"), "dataset"


def check_source_file(source: KnownSource, src: str | Path) -> Path:
    from .utils import sha256_file

    src = Path(src)
    if not src.is_file():
        raise RsadaptError(f"{src}: file not found (zoo import {source.tag} needs the authors' {source.file}, "
                           f"{source.repository}/{source.path})")
    digest = sha256_file(src)
    if digest != source.sha256:
        raise RsadaptError(f"{src}: sha256 {digest[:16]}… is not the {source.file} of {source.repository}/"
                           f"{source.path} ({source.sha256[:16]}…); refusing to import it as {source.tag}")
    return src


def import_model(tag: str, src: str | Path, zoo_dir: str | Path | None = None, *, force: bool = False) -> Path:
    """Convert the authors' file into ``zoo_dir/TAG`` (default: the user zoo) and return that folder."""
    from . import zoo
    from .card import Training
    from .convert import convert_checkpoint
    from .utils import ensure_folder

    source = known_source(tag)
    src = check_source_file(source, src)
    zoo_dir = Path(zoo_dir) if zoo_dir is not None else zoo.user_zoo_dir()
    target = zoo_dir / source.tag
    if target.exists() and not force:
        raise RsadaptError(f"{target}: already imported (give --force to replace it)")
    if target.exists() and not (target / zoo.CARD_FILE).is_file():
        raise RsadaptError(f"{target}: exists and is not a zoo model folder; refusing to replace it")
    ensure_folder(zoo_dir, "zoo")
    stats, mode = _stats_for(source)
    staging = Path(tempfile.mkdtemp(prefix=f".{source.tag}.import-", dir=zoo_dir))
    try:
        out = staging / "model"
        convert_checkpoint(source.arch, src, out, disp_range=tuple(source.disp_range), stats=stats,
                           normalization=mode, in_chans=source.in_chans, tag=split_model_name_tag(source.tag)[1],
                           bit_depth=source.bit_depth, **source.arch_kwargs)
        from .card import ModelCard

        card = ModelCard.load(out / zoo.CARD_FILE)
        card.training = Training(data=[source.data], manner="converted",
                                 stop_reason="trained by the authors; converted by rsadapt zoo import")
        card.license = source.license
        card.source = f"{source.repository}/{source.path} (sha256 {source.sha256})"
        card.description = source.description
        card.provenance = source.provenance()
        card.bit_depth = source.bit_depth
        card.save(out / zoo.CARD_FILE)
        zoo.verify_dir(out)
        return install(out, target, force=force)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def importable_rows() -> list[dict]:
    """Known sources that are not on the zoo search path yet."""
    from . import zoo
    from .zoo_sources import SOURCES

    present = set(zoo.list_tags())
    return [{"name": s.tag, "arch": s.arch, "imported": False, "file": s.file,
             "published_at": f"{s.repository}/{s.path}", "sha256": s.sha256, "license": s.license,
             "import": s.import_command()} for s in SOURCES if s.tag not in present]
