"""Arguments several verbs share to name a model and run it (eval, predict, adapt, export…)."""
from __future__ import annotations

from ..predict.geometry import check_tile_arguments  # noqa: F401  (--tile / --overlap, eval and predict)


def add_model_arguments(p) -> None:
    """``--model`` and what a bare architecture name needs."""
    p.add_argument("--model", required=True, help="zoo tag, local-dir:DIR, DIR, or an architecture name "
                   "(untrained; needs --disp-range and --normalization)")
    p.add_argument("--disp-range", nargs=2, type=int, metavar=("DMIN", "DMAX"), help="range of a bare architecture")
    p.add_argument("--normalization", choices=("image", "none"), help="normalisation of a bare architecture")
    p.add_argument("--in-chans", type=int, help="bands of a bare architecture (default: the data's)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:1 … (default: cpu)")
