"""The peer: the same model folder served by BentoML (``@bentoml.service``, one worker, no
batching), doing what a team would write by hand: OpenCV decode, the model's padding, the
graphs of the manifest's pipeline in order (the network's graph, then the stage's: no
wide-range pass) with the same session options as ours, a 16-bit KITTI PNG back. Runs in its own
venv (``.venv-peers``, bench/peers.py makes it), never imported by the service or the tests."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Annotated

import bentoml
import cv2
import numpy as np
import onnxruntime as ort
from bentoml.validators import ContentType

MODEL_DIR = Path(os.environ["PEER_MODEL_DIR"])
THREADS = int(os.environ.get("PEER_THREADS", "2"))


@bentoml.service(workers=1, traffic={"timeout": 120})
class Stereo:
    def __init__(self) -> None:
        import json

        manifest = json.loads((MODEL_DIR / "model.json").read_text())
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = THREADS
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        pipeline = manifest.get("pipeline")
        files = ([pipeline["network"]["graph"][0]["graph"]]
                 + ([pipeline["stage"]["graph"][0]["graph"]] if pipeline.get("stage") else [])
                 if pipeline else [manifest["file"]])
        self.sessions = [ort.InferenceSession(str(MODEL_DIR / f), sess_options=opts, providers=["CPUExecutionProvider"])
                         for f in files]
        self.divisor = int(manifest["divisor"])
        self.out = tempfile.mkdtemp(prefix="peer-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)

    def _views(self, path: Path) -> np.ndarray:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]
        return np.ascontiguousarray(img.transpose(2, 0, 1)).astype(np.float32) / np.float32(255.0)

    @bentoml.api
    def disparity(self, left: Path, right: Path) -> Annotated[Path, ContentType("image/png")]:
        lt, rt = self._views(left), self._views(right)
        _, h, w = lt.shape
        d = self.divisor
        ph, pw = max(2 * d, -(-h // d) * d), max(2 * d, -(-w // d) * d)
        pad = ((0, 0), (0, ph - h), (0, pw - w))
        feed = {"left": np.pad(lt, pad, mode="edge")[None], "right": np.pad(rt, pad, mode="edge")[None]}
        disp = self.sessions[0].run(["disparity"], feed)[0]
        if len(self.sessions) > 1:
            stage = self.sessions[1]
            disp = stage.run([stage.get_outputs()[0].name], {"disparity": disp, **feed})[0]
        disp = disp[0, :h, :w]
        png = np.where(disp > 0, np.maximum(np.rint(disp * 256), 1), 0).clip(0, 65535).astype(np.uint16)
        path = Path(self.out) / f"{os.getpid()}-{id(png)}.png"
        cv2.imwrite(str(path), png, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        return path
