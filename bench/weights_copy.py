"""A copy of a model folder with a checkpoint's weights (a training snapshot, or a weight
average from ``bench.choose_graph --average``), its graphs re-exported: what shipping those
weights would serve, to measure with ``bench.mix`` before anything is shipped. The copy keeps
the folder's card, so its recorded figures are still the shipped weights', except the config's
``backbone_antialias``, the checkpoint's (``save_store_weights`` carries it).

    python -m bench.weights_copy model_store/dbstereo-tiny /tmp/tiny-cand runs/tiny-run7/checkpoint.pt
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from dbstereo.cli import main as dbstereo_main
from dbstereo.net.export import without_refinement
from dbstereo.training.checkpoints import load_model_from_checkpoint
from dbstereo.training.store_weights import save_store_weights


def weights_copy(source: Path, copy: Path, checkpoint: Path) -> None:
    """``copy`` = ``source`` with ``checkpoint``'s weights (refinement taken out, as every
    shipped folder has it), then ``dbstereo export-pipeline`` on the copy."""
    model = load_model_from_checkpoint(checkpoint).eval()
    if model.refinement is not None:
        model = without_refinement(model)
    shutil.rmtree(copy, ignore_errors=True)
    shutil.copytree(source, copy)
    save_store_weights(model, copy, f"candidate from {checkpoint}")
    dbstereo_main(["export-pipeline", "--model", str(copy)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="the shipped folder")
    ap.add_argument("copy", type=Path)
    ap.add_argument("checkpoint", type=Path)
    args = ap.parse_args()
    weights_copy(args.source, args.copy, args.checkpoint)


if __name__ == "__main__":
    main()
