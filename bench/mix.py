"""The validation mix: every card command of a model folder (balanced profile), run on the
folder without ``--card``, beside the figures its card records. A copy from ``bench.stage_copy``
or ``bench.weights_copy`` starts with the shipped card, so the card's column is the shipped
model and the other the candidate: one table over every set (Aloe unshifted and over the
sequence's shifts, the rig's corners, the synthetic test, flicker, noise), so that no choice is
made on one picture.

    python -m bench.mix /tmp/tiny-cand [--only rig-corners,stability:rig]
"""

from __future__ import annotations

import argparse
import json
import shlex
import tempfile
from pathlib import Path

from dbstereo.cli import main as dbstereo_main
from dbstereo.manifest import Manifest


def figures(key: str, summary: dict) -> dict[str, float]:
    """The figures of one card entry or --json summary that the mix compares, by label."""
    name = key.split(":")[0]
    if key.startswith("stability:"):
        name = "stability " + key.split(":")[1].split("-")[0]
        m = summary["model"]
        out = {f"{name} flicker textured %": m["flicker_textured_percent"]}
        out |= {f"{name} bad-2 sigma {k} %": v for k, v in m.get("noise_bad2", {}).items()}
        if "shift_bad2" in m:
            out[f"{name} bad-2 over the shifts %"] = m["shift_bad2"]
        return out
    if "model_corners" in summary:
        c = summary["model_corners"]
        out = {f"{name} median px": c["median_px"], f"{name} > 1 px %": c["over1_percent"],
               f"{name} > 3 px %": c["over3_percent"]}
        if "model_vs_sgbm" in summary:
            out[f"{name} off strict SGBM > 3 px %"] = summary["model_vs_sgbm"]["off3_percent"]
        return out
    m = summary["model"]
    return {f"{name} EPE px": m["epe"], f"{name} bad-1 %": m["bad1"], f"{name} bad-2 %": m["bad2"]}


def run_command(command: str, folder: Path) -> dict:
    """A card command on ``folder``, without --card: its --json summary."""
    argv = shlex.split(command)[1:]  # without the leading "dbstereo"
    argv[argv.index("--model") + 1] = str(folder)
    argv = [a for a in argv if a != "--card"]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        dbstereo_main([*argv, "--json", str(out)])
        return json.loads(out.read_text())["summary"]


def mix(folder: Path, only: list[str] | None = None) -> list[tuple[str, float, float]]:
    """(label, card's figure, this run's) for every figure of every balanced card command
    (the sgbm-192 duplicates left out) or of those whose key starts with one of ``only``."""
    card = Manifest.read(folder / "model.json")
    rows = []
    for key, entry in card.metrics.items():
        if key.endswith("(sgbm-192)") or (only and not any(key.startswith(o) for o in only)):
            continue
        now = figures(key, run_command(entry["command"], folder))
        before = figures(key, entry)
        rows += [(label, before.get(label, float("nan")), value) for label, value in now.items()]
        print(f"{key}: done", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=Path, help="a model folder (a copy with a candidate's weights or settings)")
    ap.add_argument("--only", help="comma-separated card keys (prefixes) to run; default every one")
    args = ap.parse_args()
    rows = mix(args.folder, args.only.split(",") if args.only else None)
    print(f"\n{'figure':<50}{'card':>10}{'this run':>10}{'change':>10}")
    for label, before, now in rows:
        print(f"{label:<50}{before:>10.3f}{now:>10.3f}{now - before:>+10.3f}")


if __name__ == "__main__":
    main()
