"""bench.mix: a folder's card commands rerun without --card, beside what the card records."""

from __future__ import annotations

import json
import shutil

from bench.mix import mix
from dbstereo.cli import main


def _record(folder, data: str) -> None:
    assert main(["evaluate", "--model", str(folder), "--data", data, "--split", "test", "--count", "1",
                 "--height", "64", "--width", "128", "--max-disparity", "64", "--threads", "1", "--card"]) == 0


def test_the_mix_reruns_the_card_commands_on_the_folder_beside_the_card(tiny_export, tmp_path):
    folder = tmp_path / "model"
    shutil.copytree(tiny_export[2], folder)
    _record(folder, "synthetic")
    _record(folder, "stability:synthetic")
    # the card's column is what the card says: mark one recorded figure
    card = json.loads((folder / "model.json").read_text())
    recorded = card["metrics"]["synthetic-test-64x128"]["model"]["bad2"]
    card["metrics"]["synthetic-test-64x128"]["model"]["bad2"] = -1.0
    (folder / "model.json").write_text(json.dumps(card, indent=2) + "\n")
    before_run = (folder / "model.json").read_text()

    rows = {label: (before, now) for label, before, now in mix(folder)}

    assert (folder / "model.json").read_text() == before_run  # run without --card: nothing recorded
    assert rows["synthetic-test-64x128 bad-2 %"] == (-1.0, recorded)
    for label in ("synthetic-test-64x128 EPE px", "stability synthetic flicker textured %",
                  "stability synthetic bad-2 sigma 2 %", "stability synthetic bad-2 over the shifts %"):
        before, now = rows[label]
        assert before == now, label  # the same folder and deterministic commands give the card's figures
