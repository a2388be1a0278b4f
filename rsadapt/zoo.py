"""The model zoo: ``<dir>/card.json`` + ``<dir>/model.safetensors`` per model, the directory named
after the full name ``arch.tag``.

Search path for a tag: the built-in zoo (the ``zoo/`` folder of a source checkout, else the package
data ``rsadapt/_zoo`` of an installed wheel, read with :mod:`importlib.resources`), then each folder of
``RSADAPT_ZOO_PATH`` (``os.pathsep``-separated), then the user zoo (:func:`user_zoo_dir`, where
``rsadapt zoo publish`` writes by default); ``local-dir:DIR`` (or any path) names a directory
directly (names are parsed by :mod:`rsadapt.model_name`). The weights' sha256 and size are checked against the card *before* anything is loaded;
loading is strict; the card's adapter settings are applied, so what comes back is a ``SatelliteModel``.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import torch

from .card import ModelCard, Training, Weights
from .checks import check_disp_range
from .errors import RsadaptError
from .model_name import parse_model_name, split_model_name_tag
from .nn.weights import check_finite, check_state_dict, input_convs, read_safetensors, refit_input_convs
from .utils import sha256_file

CARD_FILE = "card.json"
WEIGHTS_FILE = "model.safetensors"
ZOO_PATH_ENV = "RSADAPT_ZOO_PATH"
_STORAGE_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


PACKAGED_ZOO = "_zoo"  # package data folder of a wheel: rsadapt/_zoo/<arch.tag>/, rsadapt/_zoo/recipes/


def _checkout_zoo_dir() -> Path | None:
    """The repository's ``zoo/`` when rsadapt runs from a source checkout (editable install), else None."""
    root = Path(__file__).resolve().parents[1]
    if (root / "pyproject.toml").is_file() and (root / "zoo").is_dir():
        return root / "zoo"
    return None


def _packaged_zoo_dir() -> Path:
    """``rsadapt/_zoo`` inside the installed package (importlib.resources; file-system installs only)."""
    from importlib import resources

    folder = resources.files("rsadapt").joinpath(PACKAGED_ZOO)
    if isinstance(folder, Path):
        return folder
    # A zip or other non-file-system importer: the zoo cannot be memory-mapped or hashed in place.
    return Path(str(folder))


def builtin_zoo_dir() -> Path:
    """The zoo shipped with rsadapt: the checkout's ``zoo/`` (editable) or the wheel's package data."""
    return _checkout_zoo_dir() or _packaged_zoo_dir()


def user_zoo_dir() -> Path:
    """Where ``rsadapt zoo publish`` writes by default: the first ``RSADAPT_ZOO_PATH`` entry, else the
    platform's user data folder (``$XDG_DATA_HOME/rsadapt/zoo`` or ``~/.local/share/rsadapt/zoo`` on Linux,
    ``~/Library/Application Support/rsadapt/zoo`` on macOS, ``%LOCALAPPDATA%\\rsadapt\\zoo`` on Windows).
    Never the installation: site-packages is not the user's to write."""
    entries = [p for p in os.environ.get(ZOO_PATH_ENV, "").split(os.pathsep) if p.strip()]
    if entries:
        return Path(entries[0]).expanduser()
    return _platform_data_dir() / "zoo"


def _platform_data_dir() -> Path:
    import sys

    home = Path.home()
    if sys.platform.startswith("win"):
        base = os.environ.get("LOCALAPPDATA") or os.environ.get("APPDATA") or str(home / "AppData" / "Local")
        return Path(base) / "rsadapt"
    if sys.platform == "darwin":
        return home / "Library" / "Application Support" / "rsadapt"
    xdg = os.environ.get("XDG_DATA_HOME", "").strip()
    return (Path(xdg).expanduser() if xdg and Path(xdg).is_absolute() else home / ".local" / "share") / "rsadapt"


def search_path() -> list[Path]:
    """Built-in zoo, the ``RSADAPT_ZOO_PATH`` folders, then the user zoo when it exists (earlier wins)."""
    dirs = [builtin_zoo_dir()]
    dirs += [Path(p).expanduser() for p in os.environ.get(ZOO_PATH_ENV, "").split(os.pathsep) if p.strip()]
    user = _platform_data_dir() / "zoo"
    if user.is_dir() and user not in dirs:
        dirs.append(user)
    return dirs


_warned_missing: set[str] = set()


def _warn_missing_zoo_dir(root: Path) -> None:
    if str(root) in _warned_missing:
        return
    _warned_missing.add(str(root))
    import sys

    what = "not a folder" if root.exists() else "does not exist"
    print(f"rsadapt: warning: ${ZOO_PATH_ENV} entry {root} {what}; it is skipped", file=sys.stderr)


def _tag_dirs() -> dict[str, Path]:
    found: dict[str, Path] = {}
    env = {str(Path(p).expanduser()) for p in os.environ.get(ZOO_PATH_ENV, "").split(os.pathsep) if p.strip()}
    for i, root in enumerate(search_path()):
        if not root.is_dir():
            if i > 0 and str(root) in env:  # only what the user named is worth a warning
                _warn_missing_zoo_dir(root)
            continue
        for child in sorted(root.iterdir()):
            if "." in child.name and (child / CARD_FILE).is_file():
                found.setdefault(child.name, child)  # earlier search-path entries win
    return found


def list_tags() -> list[str]:
    """Every ``arch.tag`` found on the search path (cards are not validated here; see ``verify_dir``)."""
    return sorted(_tag_dirs())


def resolve(name: str | Path) -> Path:
    """The directory of a zoo tag, a ``local-dir:DIR`` or a directory path."""
    text = str(name)
    parsed = parse_model_name(text)
    if parsed.explicit:
        path = parsed.path
        if not (path / CARD_FILE).is_file():
            raise RsadaptError(f"{path}: no {CARD_FILE} in this directory (from {text!r})")
        return path
    tags = _tag_dirs()
    if text in tags:
        return tags[text]
    path = Path(text).expanduser()
    if path.is_dir() and (path / CARD_FILE).is_file():
        return path
    if parsed.kind == "dir" or (text and path.exists()):  # a path, but not to a model
        raise RsadaptError(f"{path}: not a model directory (needs {CARD_FILE} and {WEIGHTS_FILE})")
    from .zoo_sources import known_sources

    known = known_sources().get(text)
    if known is not None:
        raise RsadaptError(f"zoo model {text!r} is not imported: get {known.file} from {known.repository}/"
                           f"{known.path}, then run `{known.import_command()}`")
    arch = split_model_name_tag(text)[0]
    close = [t for t in tags if t.startswith(arch + ".")]
    hint = f"; available for {arch}: {', '.join(close)}" if close else f"; known tags: {', '.join(tags) or 'none'}"
    raise RsadaptError(f"unknown zoo tag {text!r}{hint} (searched {', '.join(str(p) for p in search_path())})")


def verify_dir(directory: str | Path) -> ModelCard:
    """Load and validate the card, then check the weights' size and sha256 against it."""
    directory = Path(directory)
    card = ModelCard.load(directory / CARD_FILE)
    weights = directory / (card.weights.file or WEIGHTS_FILE)
    if not weights.is_file():
        raise RsadaptError(f"{weights}: weights file missing (card {directory / CARD_FILE})")
    if not card.weights.sha256:
        raise RsadaptError(f"{directory / CARD_FILE}: weights.sha256 is empty; refusing unverifiable weights")
    size = weights.stat().st_size
    if card.weights.size and size != card.weights.size:
        raise RsadaptError(f"{weights}: size {size} bytes does not match the card's {card.weights.size}; "
                           f"refusing to load")
    digest = sha256_file(weights)
    if digest != card.weights.sha256:
        raise RsadaptError(f"{weights}: sha256 {digest[:12]}… does not match the card's "
                           f"{card.weights.sha256[:12]}…; refusing to load")
    return card


def load_weights_into(network: torch.nn.Module, path: Path, dtype: str = "float32") -> None:
    state = read_safetensors(path)
    if dtype != "float32":
        state = {k: v.float() if v.is_floating_point() else v for k, v in state.items()}
    # a model rebuilt for another band count (load_model in_chans=): its declared input convs are refitted
    refit_input_convs(state, network.state_dict(), input_convs(network), str(path))
    check_state_dict(network, state, str(path))
    check_finite(state, str(path))
    network.load_state_dict(state, strict=True)


def load_model(name: str | Path, *, pretrained: bool = True, disp_range=None, in_chans: int | None = None,
               bit_depth: int | None = None, **arch_overrides: Any):
    """Rebuild the adapted model a card describes; with ``pretrained`` verify then load its weights.

    ``disp_range`` may replace the card's (the plugins' weights do not depend on the range);
    ``in_chans`` other than the card's rebuilds the network for that many bands and refits its declared
    input convs as the weights load; ``bit_depth`` (the images') other than the card's puts a percentile
    stretch to the card's bit depth before a fixed-statistics normalisation
    (:mod:`rsadapt.adapter.bitdepth`); ``arch_overrides`` update the card's arch_kwargs.
    """
    from .adapter.bitdepth import BitDepthStretch, card_for_target
    from .adapter.model import build_from_card

    directory = resolve(name)
    card = verify_dir(directory) if pretrained else ModelCard.load(directory / CARD_FILE)
    card, stretch = card_for_target(card, in_chans=in_chans, bit_depth=bit_depth, where=str(directory / CARD_FILE))
    if disp_range is not None:
        card = copy.deepcopy(card)
        card.disp_range = list(check_disp_range(disp_range))
        if card.range_strategy == "native" and card.disp_range[0] < 0:
            from .plugins import get_host

            host = get_host()
            if card.arch in host.models and not host.models.get(card.arch).capabilities.signed_range:
                card.range_strategy = "shift"
    if arch_overrides:
        card = copy.deepcopy(card)
        card.arch_kwargs = {**card.arch_kwargs, **arch_overrides}
    model = build_from_card(card)
    if pretrained:
        load_weights_into(model.network, directory / card.weights.file, card.weights.dtype)
    if stretch:
        model.normalizer = BitDepthStretch(model.normalizer, int(card.bit_depth))
    model.zoo_dir = str(directory)
    return model


def save_pretrained(model, directory: str | Path, *, tag: str | None = None, training: Training | dict | None = None,
                    metrics: dict | None = None, dtype: str = "float32", source: str | None = None,
                    description: str | None = None) -> Path:
    """Write ``model.safetensors`` then ``card.json`` (each atomically) for a ``SatelliteModel``."""
    from safetensors.torch import save

    from .adapter.model import SatelliteModel

    if not isinstance(model, SatelliteModel):
        raise RsadaptError(f"save_pretrained needs an adapted model (rsadapt.adapt), got {type(model).__name__}")
    if dtype not in _STORAGE_DTYPES:
        raise RsadaptError(f"save_pretrained: dtype {dtype!r} not one of {', '.join(_STORAGE_DTYPES)}")
    directory = Path(directory)
    card = copy.deepcopy(model.card)
    if tag is not None:
        card.tag = tag
    if training is not None:
        card.training = training if isinstance(training, Training) else Training(**training)
    if metrics is not None:
        card.metrics = dict(metrics)
    if source is not None:
        card.source = source
    if description is not None:
        card.description = description
    storage = _STORAGE_DTYPES[dtype]
    # clone: safetensors refuses tensors sharing storage; cast floats only (BN counters stay int64).
    state = {k: (v.detach().to(storage) if v.is_floating_point() else v.detach()).contiguous().clone().cpu()
             for k, v in model.network.state_dict().items()}
    check_finite(state, f"save_pretrained {directory}")  # fp16 storage can overflow to inf too
    # One metadata key only: safetensors orders several keys arbitrarily, which would change the sha256
    # of identical weights between saves (the arch is in the card).
    blob = save(state, metadata={"format": "pt"})
    import hashlib

    card.weights = Weights(file=WEIGHTS_FILE, sha256=hashlib.sha256(blob).hexdigest(), size=len(blob), dtype=dtype)
    ModelCard.from_dict(card.to_dict(), where=f"{directory / CARD_FILE}")  # never write an invalid card
    from .utils import OutputSet, ensure_folder

    ensure_folder(directory, "model")
    with OutputSet() as outputs:  # weights and card replace an older pair together, or not at all
        outputs.stage_bytes(directory / WEIGHTS_FILE, blob, "model weights")
        outputs.stage_bytes(directory / CARD_FILE, card.to_json().encode("utf-8"), "model card")
        outputs.commit()
    return directory


def card_summary(card: ModelCard) -> dict[str, Any]:
    return {"name": card.name, "arch": card.arch, "disp_range": card.disp_range, "in_chans": card.in_chans,
            "range_strategy": card.range_strategy, "normalization": card.normalization.mode,
            "manner": card.training.manner, "weights_dtype": card.weights.dtype, "size": card.weights.size,
            "metrics": card.metrics, "description": card.description}


__all__ = ["search_path", "list_tags", "resolve", "verify_dir", "load_model", "save_pretrained", "check_state_dict",
           "card_summary", "builtin_zoo_dir", "user_zoo_dir", "ZOO_PATH_ENV"]
