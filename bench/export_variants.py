"""Export every variant (random init, BatchNorm statistics spread so outputs vary), and report
export time, ONNX file size and the onnxruntime-vs-PyTorch parity at two resolutions, batch 2.
``python -m bench.export_variants [--variants tiny s m l]``"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from dbstereo.net.export import export_onnx
from dbstereo.net.model import DBStereo, count_parameters
from dbstereo.net.parity import spread_weights

from .common import add_record_flag, machine, write


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    add_record_flag(ap)
    ap.add_argument("--variants", nargs="+", default=["tiny", "s", "m", "l"])
    args = ap.parse_args()
    rows = {}
    for name in args.variants:
        torch.manual_seed(0)
        model = spread_weights(DBStereo(name))
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.onnx"
            seconds = export_onnx(model, path)
            size = path.stat().st_size
            sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
            diffs = {}
            for hw in ((128, 256), (192, 320)):
                x = torch.rand(2, 3, *hw)
                y = torch.roll(x, -7, dims=3)
                with torch.no_grad():
                    ref = model(x, y)["disp_final"].numpy()
                out = sess.run(None, {"left": x.numpy(), "right": y.numpy()})[0]
                diffs[f"{hw[0]}x{hw[1]}"] = {"max_abs_diff_px": float(np.abs(out - ref).max()),
                                             "output_std_px": float(ref.std())}
        rows[name] = {"params": count_parameters(model), "export_s": round(seconds, 1), "onnx_bytes": size,
                      "parity": diffs}
        print(name, rows[name], flush=True)
    write("export_variants", {"machine": machine(), "torch": torch.__version__, "onnxruntime": ort.__version__,
                              "results": rows}, args.record)


if __name__ == "__main__":
    main()
