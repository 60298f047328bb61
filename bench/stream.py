"""Streams against one POST per frame, through the real service (``dbstereo serve``, default
settings) and the real client: ``python -m bench.stream [--record]``.

- **Time.** A static 640x480 camera (a generated scene, whole-pixel jitter and fresh sigma-2
  noise per frame), ``--frames`` frames: one ``StereoClient.disparity`` per frame, one after the
  other, against one ``StereoClient.stream`` session (two frames in flight), alternating
  ``--rounds`` times; frames per second, per-frame latency and the ratio of the whole sequences.
- **Flicker.** The rig's and Aloe's jittered, noisy static sequences (dbstereo/stability.py),
  each through a stream with and without the temporal prior: textured pixels moving by more
  than 1 px between frames, beside SGBM 3-way's share on the same frames.
- **First frame.** The stream's first answer against the POST answer of the same pair.
- **Motion.** The generator's moving sequences (dbstereo/data/sequence.py: the camera and the
  objects move, ground truth every frame), with noise: per frame, the stream's bad-2 against
  the same frame sent alone; the worst frame's difference.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dbstereo.client import StereoClient
from dbstereo.data.sequence import moving_sequence
from dbstereo.metrics import stereo_metrics
from dbstereo.realval import real_pairs
from dbstereo.stability import JITTER, SIGMA, frame, noisy_moving, sequence_flicker

from .common import add_record_flag, machine, served, textured_pair, write


def static_frames(left: np.ndarray, right: np.ndarray, count: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    return [frame(left, right, t % len(JITTER), SIGMA, seed + t // len(JITTER)) for t in range(count)]


def timed_posts(client: StereoClient, frames) -> tuple[float, list[float], list[np.ndarray]]:
    t0 = time.perf_counter()
    lat, out = [], []
    for a, b in frames:
        t = time.perf_counter()
        out.append(client.disparity(a, b))
        lat.append(time.perf_counter() - t)
    return time.perf_counter() - t0, lat, out


def timed_stream(client: StereoClient, frames, **settings) -> tuple[float, list[float], list[np.ndarray]]:
    sent: list[float] = []

    def source():
        for pair in frames:
            sent.append(time.perf_counter())
            yield pair

    t0 = time.perf_counter()
    lat, out = [], []
    for i, (disp, _) in enumerate(client.stream(source(), **settings)):
        lat.append(time.perf_counter() - sent[i])
        out.append(disp)
    return time.perf_counter() - t0, lat, out


def flicker_through(client: StereoClient, left: np.ndarray, right: np.ndarray, prior: bool, seed: int) -> dict:
    """sequence_flicker's counts, the model's answers coming from one stream session."""
    frames = [frame(left, right, t, SIGMA, seed) for t in range(len(JITTER))]
    answers = iter([d for d, _ in client.stream(frames, prior=prior)])
    return sequence_flicker(lambda a, b: (next(answers), None), left, right, 192, SIGMA, seed)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_record_flag(ap)
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--sequences", type=int, default=16, help="moving generated sequences")
    args = ap.parse_args()
    result: dict = {"machine": machine(), "command": "python -m bench.stream", "frames": args.frames}
    with served() as (_, port), StereoClient(f"http://127.0.0.1:{port}", timeout=60) as client:
        left, right = textured_pair(480, 640)
        frames = static_frames(left, right, args.frames, seed=5)
        timed_stream(client, frames[:2])  # warm both paths
        timed_posts(client, frames[:2])
        posts, streams = [], []
        for _ in range(args.rounds):
            posts.append(timed_posts(client, frames))
            streams.append(timed_stream(client, frames))
        post_s = float(np.median([p[0] for p in posts]))
        stream_s = float(np.median([s[0] for s in streams]))
        result["time"] = {
            "size": [480, 640], "post_total_s": post_s, "stream_total_s": stream_s,
            "stream_over_post": stream_s / post_s, "post_fps": args.frames / post_s, "stream_fps": args.frames / stream_s,
            "post_latency_ms": float(np.median([v for p in posts for v in p[1]]) * 1000),
            "stream_latency_ms": float(np.median([v for s in streams for v in s[1]]) * 1000)}
        t = result["time"]
        print(f"640x480, {args.frames} frames: one POST per frame {post_s:.2f} s ({t['post_fps']:.2f} fps, "
              f"{t['post_latency_ms']:.0f} ms each); stream {stream_s:.2f} s ({t['stream_fps']:.2f} fps, "
              f"{t['stream_latency_ms']:.0f} ms from send to answer): {t['stream_over_post']:.2f}x")

        first_post = client.disparity(*frames[0])
        first_stream = next(iter(client.stream(frames[:1])))[0]
        result["first_frame_within_0.01px_percent"] = float((np.abs(first_stream - first_post) <= 0.01).mean() * 100)
        print(f"first frame: {result['first_frame_within_0.01px_percent']:.3f} % of pixels within 0.01 px of the POST")

        rows = []
        for n, (name, lv, rv) in enumerate(real_pairs()):
            row: dict = {"pair": name}
            for prior in (False, True):
                counts = flicker_through(client, lv, rv, prior, seed=n)
                key = "prior" if prior else "no_prior"
                row[key] = counts["model_textured"][0] / max(1, counts["model_textured"][1]) * 100
                row["sgbm"] = counts["sgbm_textured"][0] / max(1, counts["sgbm_textured"][1]) * 100
            rows.append(row)
            print(f"flicker {name}: without the prior {row['no_prior']:.2f} %, with {row['prior']:.2f} %, SGBM "
                  f"{row['sgbm']:.2f} %")
        result["flicker_textured_percent"] = rows

        motion = []
        for seed in range(args.sequences):
            seq = moving_sequence(seed, frames=8)
            noisy_frames = noisy_moving(seq, seed)
            alone = [client.disparity(a, b) for a, b in noisy_frames]
            streamed = [d for d, _ in client.stream(noisy_frames)]
            diffs = [stereo_metrics(s, f["disparity"], 192)["bad2"] - stereo_metrics(a, f["disparity"], 192)["bad2"]
                     for s, a, f in zip(streamed, alone, seq, strict=True)]
            motion.append({"sequence": seed, "worst_bad2_points_over_single": float(max(diffs)),
                           "mean_bad2_points_over_single": float(np.mean(diffs))})
            print(f"moving sequence {seed}: worst frame {max(diffs):+.2f} points of bad-2 against single requests, "
                  f"mean {np.mean(diffs):+.2f}")
        result["moving"] = motion
    result["targets"] = {
        "flicker at most half SGBM's on every pair": all(r["prior"] <= r["sgbm"] / 2 for r in rows),
        "stream at most 0.7x one POST per frame": result["time"]["stream_over_post"] <= 0.7,
        "first frame 99.5 % within 0.01 px": result["first_frame_within_0.01px_percent"] >= 99.5,
        "no moving frame 0.5 points worse": all(m["worst_bad2_points_over_single"] <= 0.5 for m in motion)}
    for k, v in result["targets"].items():
        print(f"{k}: {'holds' if v else 'MISSED'}")
    print(f"wrote {write('stream', result, args.record)}")


if __name__ == "__main__":
    main()
