"""``dbstereo infer``: one pair, or a folder of pairs, through a running service (the client in
client.py), with bounded parallel jobs, a progress bar and a summary of what failed. Torch-free."""

from __future__ import annotations

import argparse
import sys
import threading
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from .client import StereoClient, StereoError
from .stream_client import StreamClosed

EXT = {"png16": ".png", "npy": ".npy", "npz": ".npz", "color": ".png"}
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")


def find_pairs(folder: Path) -> list[tuple[str, Path, Path]]:
    """(name, left, right) in a folder, in any of three layouts: ``left/`` and ``right/`` with the
    same file names; ``NAME_left.*`` beside ``NAME_right.*``; Middlebury's ``NAME/im0.png`` and
    ``NAME/im1.png``."""
    pairs: list[tuple[str, Path, Path]] = []
    if (folder / "left").is_dir() and (folder / "right").is_dir():
        for lp in sorted((folder / "left").iterdir()):
            rp = folder / "right" / lp.name
            if lp.suffix.lower() in IMAGE_SUFFIXES and rp.exists():
                pairs.append((lp.stem, lp, rp))
    for lp in sorted(folder.glob("*_left.*")):
        rp = lp.with_name(lp.name.replace("_left.", "_right."))
        if lp.suffix.lower() in IMAGE_SUFFIXES and rp.exists():
            pairs.append((lp.name.split("_left.")[0], lp, rp))
    for lp in sorted(folder.glob("*/im0.png")):
        rp = lp.with_name("im1.png")
        if rp.exists():
            pairs.append((lp.parent.name, lp, rp))
    return pairs


class Progress:
    """A one-line text bar on stderr: done/total and failures so far."""

    def __init__(self, total: int, width: int = 30) -> None:
        self.total, self.width, self.done, self.failed = total, width, 0, 0
        self._lock = threading.Lock()

    def step(self, ok: bool) -> None:
        with self._lock:
            self.done += 1
            self.failed += 0 if ok else 1
            filled = self.width * self.done // max(self.total, 1)
            sys.stderr.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {self.done}/{self.total}"
                             f"  failed {self.failed}")
            if self.done == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def _fields(args: argparse.Namespace) -> dict:
    from .client import calibration_text

    return {k: v for k, v in {"format": args.format, "model": args.model, "min_confidence": args.min_confidence,
                              "max_side": args.max_side, "rig": args.rig, "quality": args.quality,
                              "calibration": calibration_text(args.calibration)}.items() if v is not None}


def write_disparity(path: Path, disparity, fmt: str) -> None:
    """A streamed answer (float32, NaN invalid) as the POST route would have sent it: 16-bit PNG
    (value = disparity x 256, 0 invalid) or NPY."""
    import numpy as np

    if fmt == "npy":
        np.save(path, disparity.astype(np.float32))
        return
    import cv2

    scaled = np.where(np.isfinite(disparity), np.clip(disparity * 256.0, 0, 65535), 0)
    cv2.imwrite(str(path), np.rint(scaled).astype(np.uint16))


def run_stream(client: StereoClient, args: argparse.Namespace) -> int:
    """``--stream DIR``: the folder's pairs, in name order, as one /v1/stream session."""
    import time

    fmt = args.format or "png16"
    if fmt not in ("png16", "npy"):
        print("error: --stream writes png16 or npy", file=sys.stderr)
        return 2
    pairs = find_pairs(Path(args.stream))
    if not pairs:
        print(f"no pairs in {args.stream}", file=sys.stderr)
        return 1
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    settings = {k: v for k, v in {"min_confidence": args.min_confidence, "rig": args.rig, "quality": args.quality,
                                  "calibration": args.calibration}.items() if v is not None}
    progress = Progress(len(pairs))
    t0 = time.perf_counter()
    frames = ((lp, rp) for _, lp, rp in pairs)
    try:
        for (name, _, _), (disp, _) in zip(pairs, client.stream(frames, args.model, prior=not args.no_prior,
                                                                 **settings), strict=True):
            if disp is not None:
                write_disparity(out / f"{name}{EXT[fmt]}", disp, fmt)
            progress.step(disp is not None)
    except (StereoError, StreamClosed, OSError) as e:
        print(f"\nerror: {e}", file=sys.stderr)
        return 1
    seconds = time.perf_counter() - t0
    print(f"{progress.done - progress.failed} of {len(pairs)} frames written to {out} in {seconds:.1f} s "
          f"({len(pairs) / seconds:.1f} frames/s); dropped {progress.failed}")
    return 1 if progress.failed else 0


def run(args: argparse.Namespace) -> int:
    route = "/v1/disparity"
    with StereoClient(args.url, timeout=args.timeout, retries=args.retries) as client:
        if args.stream is not None:
            return run_stream(client, args)
        if args.pairs is None:
            if args.left is None or args.right is None:
                raise SystemExit("give LEFT RIGHT, or --pairs DIR")
            try:
                body = client.raw(route, Path(args.left), Path(args.right), **_fields(args))
            except StereoError as e:
                print(f"error: {e}", file=sys.stderr)
                return 1
            Path(args.output).write_bytes(body)
            return 0
        pairs = find_pairs(Path(args.pairs))
        if not pairs:
            print(f"no pairs in {args.pairs} (left/ + right/, NAME_left.* + NAME_right.*, or NAME/im0.png + "
                  "im1.png)", file=sys.stderr)
            return 1
        out = Path(args.output)
        out.mkdir(parents=True, exist_ok=True)
        progress = Progress(len(pairs))
        failures: dict[str, str] = {}

        def one(name: str, lp: Path, rp: Path) -> None:
            body = client.raw(route, lp, rp, **_fields(args))
            (out / f"{name}{EXT[args.format or 'png16']}").write_bytes(body)

        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = {pool.submit(one, *p): p[0] for p in pairs}
            for fut in as_completed(futures):
                err = fut.exception()
                if err is not None:
                    failures[futures[fut]] = str(err)
                progress.step(err is None)
        print(f"{len(pairs) - len(failures)} of {len(pairs)} pairs written to {out}")
        for name, why in sorted(failures.items()):
            print(f"  failed {name}: {why}")
        return 1 if failures else 0


def add_parser(sub) -> None:
    q = sub.add_parser("infer", help="disparity of a pair or a folder of pairs from a running service")
    q.add_argument("left", nargs="?")
    q.add_argument("right", nargs="?")
    q.add_argument("--pairs", help="folder of pairs instead of LEFT RIGHT")
    q.add_argument("--stream", help="folder of pairs sent in name order as one /v1/stream session (a camera's "
                                    "frames: the temporal prior applies; docs/api.md)")
    q.add_argument("--no-prior", dest="no_prior", action="store_true", help="--stream without the temporal prior")
    q.add_argument("-o", "--output", required=True, help="output file (one pair) or folder (--pairs, --stream)")
    q.add_argument("--url", default="http://127.0.0.1:8000")
    q.add_argument("--format", choices=sorted(EXT), help="png16 (default), npy, npz or color")
    q.add_argument("--model")
    q.add_argument("--min-confidence", dest="min_confidence", type=float)
    q.add_argument("--max-side", dest="max_side", type=int)
    q.add_argument("--quality", choices=("fast", "balanced", "best"),
                   help="quality profile (GET /v1/models lists each model's); default: the service's")
    q.add_argument("--rig", help="raw frames of a rig the service loaded (GET /v1/rigs): rectified first")
    q.add_argument("--calibration", help="raw frames, with this calibration (JSON, or OpenCV FileStorage YAML/XML)")
    q.add_argument("--jobs", type=int, default=2, help="pairs in flight at once (--pairs)")
    q.add_argument("--timeout", type=float, default=30.0, help="per-request deadline, seconds")
    q.add_argument("--retries", type=int, default=3, help="retries of 503 and refused connections")
    q.set_defaults(func=run)
