"""A copy of a model folder with stage settings changed, to measure a setting with the card
commands before shipping it: the card's config and its pipeline's native guided_stage params
(what ``dbstereo export-pipeline`` would write; the stage graphs are left as they are, so only
the native path, the CPU's, runs the new setting). The runtime's own settings (``RUNTIME``: the
manifest's fields, no graph involved) reach every provider.

    python -m bench.stage_copy model_store/dbstereo-tiny /tmp/tiny-s05 --set guided_view_sigma=0.5
    python -m bench.stage_copy model_store/dbstereo-tiny /tmp/tiny-n06 --set network_view_sigma=0.6
    python -m bench.stage_copy model_store/dbstereo-tiny /tmp/tiny-p2 --set network_phases=2
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from dbstereo.runtime.guided_settings import CASTS, CONFIG_KEYS

# Config keys of the guided stage and the native step's params they become (guided_settings.py),
# those a number sets (not the steps' list, nor the cap).
PARAMS = {key: param for key, param in CONFIG_KEYS.items() if key not in ("propagation_steps", "guided_prior_cap")}
# The blocks each key reaches, where not every stage block: the half_stage and deep_stage keep
# their own rounds (export_pipeline).
BLOCKS = {"propagation_rounds": ("stage",)}
# Manifest fields the runtime reads itself (executor.py).
RUNTIME = {"network_view_sigma": float, "network_phases": int}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source")
    ap.add_argument("copy")
    ap.add_argument("--set", action="append", required=True, metavar="KEY=VALUE",
                    help=f"a setting: {', '.join([*PARAMS, *RUNTIME])}")
    args = ap.parse_args()
    src, dst = Path(args.source), Path(args.copy)
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    card = json.loads((dst / "model.json").read_text())
    for item in args.set:
        key, _, value = item.partition("=")
        if key in RUNTIME:
            card[key] = RUNTIME[key](value)
            continue
        if key not in PARAMS:
            raise SystemExit(f"--set {key}: one of {', '.join([*PARAMS, *RUNTIME])}")
        card["config"][key] = CASTS[PARAMS[key]](value)
        for block in BLOCKS.get(key, ("stage", "half_stage", "deep_stage")):
            for step in (card.get("pipeline") or {}).get(block, {}).get("native") or []:
                if step.get("native") == "guided_stage":
                    step["params"][PARAMS[key]] = card["config"][key]
    (dst / "model.json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"{dst}: {', '.join(args.set)}")


if __name__ == "__main__":
    main()
