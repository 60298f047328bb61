"""Parameter counts and GFLOPs of each variant (FLOPs counted on the meta device: no memory,
no compute, so even L at 544x960 costs a second)."""

from __future__ import annotations

import torch

from ..config import VARIANTS
from .model import DBStereo, count_parameters


def gflops(model: DBStereo, height: int = 544, width: int = 960) -> float:
    """Multiply-adds x 2 of one forward pass on one pair, in units of 1e9."""
    from torch.utils.flop_counter import FlopCounterMode

    meta = DBStereo(model.cfg).to("meta").eval()
    x = torch.empty(1, 3, height, width, device="meta")
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        meta(x, x)
    return counter.get_total_flops() / 1e9


def variant_table(height: int = 544, width: int = 960) -> dict[str, dict[str, float]]:
    table = {}
    for name in VARIANTS:
        with torch.device("meta"):
            model = DBStereo(name)
        table[name] = {"params": count_parameters(model), "gflops": round(gflops(model, height, width), 2)}
    return table
