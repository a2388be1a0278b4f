"""Arguments several verbs share to name a model and run it (eval, predict, adapt, export…)."""
from __future__ import annotations


def add_model_arguments(p) -> None:
    """``--model`` and what a bare architecture name needs."""
    p.add_argument("--model", required=True, help="zoo tag, local-dir:DIR, DIR, or an architecture name "
                   "(untrained; needs --disp-range and --normalization)")
    p.add_argument("--disp-range", nargs=2, type=int, metavar=("DMIN", "DMAX"), help="range of a bare architecture")
    p.add_argument("--normalization", choices=("image", "none"), help="normalisation of a bare architecture")
    p.add_argument("--in-chans", type=int, help="bands of a bare architecture (default: the data's)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: cpu)")


def check_tile_arguments(tile, overlap) -> None:
    """--tile / --overlap as the help describes them: positive tile, overlap > 0 (3/8 of it must exceed the
    reach of the tile border, which 0 never does) and smaller than the tile."""
    from ..errors import RsadaptError

    if tile is not None and tile <= 0:
        raise RsadaptError(f"--tile must be a positive number of pixels, got {tile}")
    if overlap is None or overlap == "auto":
        return
    if overlap < 0:
        raise RsadaptError(f"--overlap must be a positive number of pixels or 'auto', got {overlap}")
    if overlap == 0:
        raise RsadaptError("--overlap 0 is not allowed: 3/8 of the overlap must exceed the reach of the tile border "
                           "(use 'auto' to measure it)")
    if tile is not None and overlap >= tile:
        raise RsadaptError(f"--overlap {overlap} must be smaller than --tile {tile}")
