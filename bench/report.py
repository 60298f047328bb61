"""Render the benchmarks page (docs/benchmarks.md) and the README's short results from what the
commands wrote: the model cards in model_store/*/model.json and bench/results/*.json.
``python -m bench.report --write`` replaces both blocks between their markers; a test keeps them
and their sources in step."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path

from dbstereo.data.datasets import GENERATED
from dbstereo.manifest import Manifest

ROOT = Path(__file__).resolve().parent.parent
START, END = "<!-- results -->", "<!-- /results -->"


def up(x: float, digits: int) -> str:
    """Round towards +inf: our errors, times and ratios never look better than measured."""
    return f"{math.ceil(x * 10**digits - 1e-9) / 10**digits:.{digits}f}"


def down(x: float, digits: int) -> str:
    """Round towards -inf: for the baseline's errors and times and our throughput, so no comparison flatters us."""
    return f"{math.floor(x * 10**digits + 1e-9) / 10**digits:.{digits}f}"


def _fmt(m: dict, rnd: Callable[[float, int], str] = up) -> str:
    return " | ".join([rnd(m["epe"], 2), *(rnd(m[k], 1) for k in ("bad1", "bad2", "bad3", "d1"))])


def _is_real(key: str) -> bool:
    """Metrics keys of real scenes (Middlebury, KITTI, ETH3D files), as opposed to our generator."""
    return not key.startswith(GENERATED)


def _accuracy_block(man: Manifest, key: str, res: dict) -> list[str]:
    out = [f"**{man.name}** {man.version} on `{key}` ({res['pairs']} pair(s); {res['machine']}):", "",
           f"`{res['command']}`", "",
           "| method | EPE px | bad-1 % | bad-2 % | bad-3 % | D1 % |", "| --- | --- | --- | --- | --- | --- |",
           f"| {man.name} | {_fmt(res['model'])} |"]
    if "sgbm_holes" in res:
        out += [f"| OpenCV SGBM 3-way, holes counted as errors | {_fmt(res['sgbm_holes'], down)} |",
                f"| OpenCV SGBM 3-way, holes filled | {_fmt(res['sgbm_filled'], down)} |"]
        if _is_real(key):  # on real scenes SGBM is judged at its best: holes filled
            r_bad2 = res["model"]["bad2"] / res["sgbm_filled"]["bad2"]
            out += ["", f"Ratios: bad-2 {up(r_bad2, 2)}x SGBM (holes filled), "
                        f"EPE {up(res['model']['epe'] / res['sgbm_filled']['epe'], 2)}x SGBM (holes filled); "
                        f"SGBM density {res.get('sgbm_density_percent', float('nan')):.1f} %."]
        else:
            r_bad2 = res["model"]["bad2"] / res["sgbm_holes"]["bad2"]
            r_epe = res["model"]["epe"] / res["sgbm_filled"]["epe"]
            out += ["", f"Ratios: bad-2 {up(r_bad2, 2)}x SGBM (holes as errors), EPE {up(r_epe, 2)}x SGBM (holes filled); "
                        f"SGBM density {res.get('sgbm_density_percent', float('nan')):.1f} %."]
    sp = res["model"].get("sparsification_bad2")
    if sp:
        out += ["", "Confidence (the model's second output): bad-2 % of the most confident pixels, against the oracle "
                    "that keeps the most accurate ones (`min_confidence` drops the rest):", "",
                "| pixels kept | " + " | ".join(f"{k:g} %" for k in sp["kept_percent"]) + " |",
                "| --- | " + " | ".join("---" for _ in sp["kept_percent"]) + " |",
                f"| {man.name} bad-2 % | " + " | ".join(up(b, 1) for b in sp["bad"]) + " |",
                "| oracle bad-2 % | " + " | ".join(up(o, 1) for o in sp["oracle"]) + " |"]
    return out + [""]


def _corner_block(man: Manifest, key: str, res: dict) -> list[str]:
    """A rig-corners card entry: disparity at a real rig's chessboard corners (rig_corners.py)."""
    m, sg = res["model_corners"], res.get("sgbm_corners")
    out = [f"**{man.name}** {man.version} at a real rig's chessboard corners, `{key}` ({m['corners']} corners, "
           f"{res['pairs']} pairs, rectified f {down(res['focal_px'], 1)} px, baseline {res['baseline']:.4f} m; "
           f"calibration: {res['calibration']}; {res['machine']}):", "", f"`{res['command']}`", "",
           "| method | median error px | corners off by > 1 px % | corners off by > 3 px % |",
           "| --- | --- | --- | --- |",
           f"| {man.name} | {up(m['median_px'], 2)} | {up(m['over1_percent'], 1)} | {up(m['over3_percent'], 1)} |"]
    if sg:
        out.append(f"| OpenCV SGBM 3-way, holes counted as errors | {down(sg['median_px'], 2)} | "
                   f"{down(sg['over1_percent'], 1)} | {down(sg['over3_percent'], 1)} |")
    by = m.get("over3_by_confidence")
    if by:
        out += ["", "Confidence: corners off by > 3 px among the most confident ones:", "",
                "| corners kept | " + " | ".join(f"{k:g} %" for k in by["kept_percent"]) + " |",
                "| --- | " + " | ".join("---" for _ in by["kept_percent"]) + " |",
                f"| {man.name} > 3 px % | " + " | ".join(up(v, 1) for v in by["over3_percent"]) + " |"]
    return out + [""]


def accuracy_section() -> list[str]:
    """Real scenes first (what users judge us by), then the synthetic test split."""
    cards = [Manifest.read(p) for p in sorted((ROOT / "model_store").glob("*/model.json"))]
    out: list[str] = []
    corners = [(man, key, res) for man in cards for key, res in man.metrics.items() if "model_corners" in res]
    if corners:
        out += ["### A real rig: near, repetitive targets", ""]
        for man, key, res in corners:
            out += _corner_block(man, key, res)
    for real in (True, False):
        blocks = [(man, key, res) for man in cards for key, res in man.metrics.items()
                  if "model" in res and "frames" not in res and _is_real(key) == real]
        if blocks:
            out += ["### Real scenes" if real else "### Synthetic test split", ""]
        for man, key, res in blocks:
            out += _accuracy_block(man, key, res)
    stability = [(man, key, res) for man in cards for key, res in man.metrics.items() if "frames" in res]
    if stability:
        out += _stability_section(stability)
    for man in cards:
        tr = man.training
        if tr.get("weights") == "trained":
            out += [f"{man.name}: trained {tr.get('steps')} steps ({len(tr.get('phases', []))} phase(s)) in "
                    f"{up(tr.get('wall_time_s', 0) / 60, 0)} min on {tr.get('hardware', 'unknown hardware')}; "
                    f"commands and recipe in the card (`model.json`).", ""]
    return out


def _stability_section(rows: list[tuple[Manifest, str, dict]]) -> list[str]:
    """Flicker and noise cost (dbstereo/stability.py), each model beside SGBM 3-way on the same
    frames: our shares and errors rounded up, SGBM's down."""
    sigmas = sorted({k for _, _, r in rows for k in r.get("sgbm", {}).get("noise_bad2", {})}, key=float)
    first = rows[0][2]
    draws = max(r.get("noise_draws", 1) for _, _, r in rows)
    out = ["### Stability: static scenes, fresh sensor noise and jitter every frame", "",
           f"`dbstereo evaluate --data stability:SPEC --baseline sgbm --card`: per pair, {first['frames']} frames, each "
           f"shifted by whole pixels and given fresh Gaussian noise (sigma {first['sigma']:g} grey levels) per view; "
           "flicker is the share of pixels whose disparity moves by more than 1 px between consecutive frames "
           "(the shift undone), on all pixels and on those where SGBM 3-way answers in both frames; noise cost is "
           f"bad-2 at each sigma (SGBM's holes filled), where the set has ground truth: the mean over {draws} draws "
           "of the noise, and the range one draw of sigma-2 noise gave (the pairs' mean per draw); the shift cost "
           f"is bad-2 without noise on the pairs moved by each of the {first['frames']} frames' shifts (the "
           "network answers on a 1/4 grid, so each shift is another draw of its phase): the mean and the range.", "",
           "| model | data | pairs | flicker all % | flicker textured % | SGBM flicker textured % | "
           + " | ".join(f"bad-2 s={k} % | SGBM bad-2 s={k} %" for k in sigmas)
           + " | bad-2 s=2, one draw % | bad-2 over shifts % | SGBM bad-2 over shifts % | bad-2, one shift % |",
           "| --- | --- | --- | --- | --- | --- |" + " --- | --- |" * len(sigmas) + " --- | --- | --- | --- |"]
    for man, key, res in rows:
        m, g = res.get("model", {}), res.get("sgbm", {})
        noise = [(m.get("noise_bad2", {}).get(k), g.get("noise_bad2", {}).get(k)) for k in sigmas]
        out.append(f"| {man.name} {man.version} | `{key.removeprefix('stability:')}` | {res['pairs']} | "
                   f"{up(m['flicker_all_percent'], 2)} | {up(m['flicker_textured_percent'], 2)} | "
                   f"{down(g['flicker_textured_percent'], 2)} | "
                   + " | ".join(("-" if a is None else up(a, 2)) + " | " + ("-" if b is None else down(b, 2))
                                for a, b in noise) + " | " + _span(m.get("noise_bad2_span", {}).get("2")) + " | "
                   + ("-" if "shift_bad2" not in m else up(m["shift_bad2"], 2)) + " | "
                   + ("-" if "shift_bad2" not in g else down(g["shift_bad2"], 2)) + " | "
                   + _span(m.get("shift_bad2_span")) + " |")
    return out + [""]


def _span(span: list[float] | None) -> str:
    """A range of our errors, widened (low end down, high end up): '-' without one."""
    return "-" if not span else f"{down(span[0], 2)}-{up(span[1], 2)}"


def _targets(targets: dict[str, bool]) -> str:
    """A bench's targets line: each target and whether the recorded run holds it."""
    return "Targets: " + ", ".join(f"{k} {'holds' if v else 'MISSED'}" for k, v in targets.items()) + "."


def _result(name: str) -> dict | None:
    """What ``python -m bench.NAME --record`` wrote (bench/results/NAME.json), None before it ran."""
    path = ROOT / "bench/results" / f"{name}.json"
    return json.loads(path.read_text()) if path.exists() else None


def _stages(cfg: dict) -> str:
    """Matching cost | propagation steps x rounds | search radius, from a manifest config."""
    if not cfg.get("search_radius"):
        return "- | - | -"
    steps = cfg.get("propagation_steps")
    prop = f"{list(steps)} x {cfg.get('propagation_rounds') or 1}" if steps else "-"
    return f"{cfg.get('full_res_matching') or 'zncc'} | {prop} | {cfg['search_radius']}"


def _faster(budget: dict) -> str:
    speedup = budget.get("min_speedup")
    return f"at least {speedup:.2f}x the float model's speed" if speedup else "faster"


def latency_section() -> list[str]:
    d = _result("latency")
    if d is None:
        return []
    out = [f"Latency, `python -m bench.latency` ({d['size'][1]}x{d['size'][0]}, onnxruntime CPU, {d['threads']} threads, "
           f"median of {d['repeats']}, one run; {d['machine']['cores_usable']} usable cores). Raw: `session.run` "
           "on the prepared pair, every raw timing of the run interleaved with the others in turns of 3 runs. "
           "Service: the whole request through the real app (PNG upload and decode, queue, "
           "inference, 16-bit PNG encode), with Server-Timing's `infer` (the session's own time) beside it:", "",
           "| method | raw ms per pair | x SGBM 3-way | service ms per request | service `infer` ms |",
           "| --- | --- | --- | --- | --- |"]
    for name, r in d["results"].items():
        rnd = down if name.startswith("opencv") else up
        sv = r.get("service")
        tail = f"{up(sv['median_ms'], 1)} | {up(sv['infer_ms'], 1)}" if sv else "- | -"
        out.append(f"| {name} | {rnd(r['median_ms'], 1)} | {up(r['ratio_to_sgbm'], 2)} | {tail} |")
    stages = d.get("stages") or {}
    if stages:
        default = next((k for k in d["results"] if k == "dbstereo-tiny"), None)
        full = d["results"][default]["median_ms"] if default else None
        out += ["", "What each full-resolution stage costs, in the same run (`--stages`: the shipped weights exported "
                "with `dbstereo export --without-propagation` / `--without-search`, raw `session.run`):", "",
                "| graph | matching cost | propagation steps x rounds | search radius | raw ms per pair | vs shipped |",
                "| --- | --- | --- | --- | --- | --- |"]
        if full is not None:
            cfg = json.loads((ROOT / "model_store" / default / "model.json").read_text())["config"]
            out.append(f"| {default} (shipped) | {_stages(cfg)} | {up(full, 1)} | - |")
        for name, r in stages.items():
            diff = f"{up(full - r['median_ms'], 1)} ms less" if full is not None else "-"
            out.append(f"| {name} | {_stages(r['config'])} | {up(r['median_ms'], 1)} | {diff} |")
    runtime = d.get("runtime", {})
    if runtime:
        out += ["", "The pipeline's blocks, native (numba between the stage-free graphs: what runs on CPU) and as "
                    "graphs (onnxruntime: every block as its graph, as on a host without numba), one pass, in the "
                    "same run:", "",
                "| model | network natively ms | + native stage ms | "
                "stage native ms (difference) | x the network | "
                "stage timed alone ms | x the network | all graphs ms | stage as a graph ms | "
                "+ wide-range pass ms (shipped) |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, r in runtime.items():
            wide = f"{up(r['shipped_ms'], 1)} (+{up(r['wide_range_ms'], 1)})" if "wide_range_ms" in r else "-"
            alone = (f"{up(r['stage_alone_ms'], 1)} | {up(r['stage_alone_over_bare'], 2)}"
                     if "stage_alone_ms" in r else "- | -")
            parts = (f" ({down(r['stage_free_graph_ms'], 1)} + {down(r['native_upsampler_ms'], 1)})"
                     if "native_upsampler_ms" in r else "")
            out.append(f"| {name} | {down(r['bare_network_ms'], 1)}{parts} | {up(r['native_ms'], 1)} | "
                       f"{up(r['native_stage_ms'], 1)} | {up(r['native_stage_over_bare'], 2)} | "
                       f"{alone} | "
                       f"{up(r['graph_ms'], 1)} | {up(r['graph_stage_ms'], 1)} | {wide} |")
    compare = d.get("compare") or {}
    if compare:
        out += ["", "Against other graphs of the same model, in the same run (`--compare`, raw `session.run`):", "",
                "| other graph | its ms per pair | shipped | shipped ms per pair | shipped / other |",
                "| --- | --- | --- | --- | --- |"]
        for name, r in compare.items():
            out.append(f"| {name} | {down(r['median_ms'], 1)} | {r['shipped_version']} | {up(r['shipped_median_ms'], 1)} "
                       f"| {up(r['shipped_over_other'], 3)} |")
    return out + [""]


def sizes_section() -> list[str]:
    d = _result("latency_sizes")
    if d is None:
        return []
    models = [k for k in d["results"][0] if k.startswith("dbstereo")]
    out = [f"Latency at camera sizes, `{d['command']}` (onnxruntime CPU, {d['threads']} threads, median of "
           f"{d['repeats']}, each size's timings interleaved; {d['machine']['cores_usable']} usable cores): raw, the "
           "whole pipeline (with the wide-range pass), ms per pair and per megapixel, beside SGBM 3-way with 192 "
           "disparities. Service: the default model through the real app with the default settings (warm-up "
           "480x640), the arena policy as shipped (a size that comes back is kept resident) against giving "
           "the memory back after every run larger than the warm-up (`DBSTEREO_ARENA_ADOPT_AFTER=0`), requests "
           "alternating between the two:", "",
           "| size | SGBM ms (ms/MP) | " + " | ".join(f"{m} ms (ms/MP, x SGBM)" for m in models)
           + " | service, adopting ms | service infer ms (ms/MP, x its 640x480 rate) | service, giving back ms |",
           "| --- | --- | " + " | ".join("---" for _ in models) + " | --- | --- | --- |"]
    base = next((r["service"]["adopting_infer_ms"] / r["megapixels"] for r in d["results"]
                 if r["size"] == [480, 640] and "adopting_infer_ms" in r["service"]), None)
    for r in d["results"]:
        h, w = r["size"]
        mp = r["megapixels"]
        sg = r["opencv-sgbm-3way"]["median_ms"]
        cells = " | ".join(f"{up(r[m]['median_ms'], 1)} ({up(r[m]['median_ms'] / mp, 0)}, {up(r[m]['ratio_to_sgbm'], 2)})"
                           for m in models)
        sv = r["service"]
        infer = sv.get("adopting_infer_ms")
        rate = "-" if infer is None else (f"{up(infer, 1)} ({up(infer / mp, 0)}"
                                          + (f", {up(infer / mp / base, 2)}x" if base else "") + ")")
        out.append(f"| {w}x{h} | {down(sg, 1)} ({down(sg / mp, 0)}) | {cells} | {up(sv['adopting_ms'], 1)} | "
                   f"{rate} | {up(sv['always_giving_back_ms'], 1)} |")
    return out + [""]


def _profile_metrics(man: Manifest, quality: str) -> dict:
    """A profile's accuracy entries: balanced's are the card's own."""
    return man.metrics if quality == "balanced" else man.profiles[quality].metrics if man.profiles else {}


def _entry(metrics: dict, prefix: str, field: str) -> dict | None:
    return next((r for k, r in metrics.items() if k.startswith(prefix) and field in r), None)


def profiles_section() -> list[str]:
    """Each model's quality profiles (dbstereo/runtime/profiles.py): how each runs, its time at two
    sizes beside SGBM 3-way with 192 disparities (``python -m bench.profiles --card``), and its
    accuracy and stability on every real set (``dbstereo evaluate --quality Q --card``)."""
    cards = [m for m in (Manifest.read(p) for p in sorted((ROOT / "model_store").glob("*/model.json"))) if m.profiles]
    if not cards:
        return []
    out = ["### Quality profiles", "",
           "`quality=fast|balanced|best` on every route (GET /v1/models lists each model's). Time: "
           "`python -m bench.profiles` (raw through the runtime, and Server-Timing `infer` through the service with "
           "default settings), each size one interleaved run beside OpenCV SGBM 3-way with 192 disparities. "
           "Accuracy: each profile's `dbstereo evaluate --quality Q` card commands (listed in `model.json`); Aloe's "
           "SGBM is SGBM-192, holes filled; the rig's SGBM has its range set from the corners.", "",
           "| model | profile | how it runs | 640x480 ms (x SGBM-192) | 1280x720 ms (x SGBM-192) | Aloe bad-2 % "
           "(SGBM-192) | rig median px / > 3 px % | flicker textured % Aloe / rig | Aloe bad-2 s=0/2/4 % |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for man in cards:
        assert man.profiles is not None
        for quality, profile in man.profiles.items():
            metrics = _profile_metrics(man, quality)
            times = []
            for size in ("640x480", "1280x720"):
                t = profile.latency.get("sizes", {}).get(size)
                times.append(f"{up(t['service_infer_ms'], 1)} ({up(t['service_infer_over_sgbm_192'], 2)})"
                             if t else "-")
            aloe = next((r for k, r in metrics.items() if k.startswith("middlebury") and k.endswith("(sgbm-192)")
                         and "model" in r), None)
            rig = _entry(metrics, "rig-corners", "model_corners")
            flick = [_entry(metrics, f"stability:{name}", "frames") for name in ("middlebury", "rig")]
            noise = (flick[0] or {}).get("model", {}).get("noise_bad2", {})
            out.append(
                f"| {man.name} {man.version} | {quality} | {profile.description} | {times[0]} | {times[1]} | "
                + (f"{up(aloe['model']['bad2'], 2)} ({down(aloe['sgbm_filled']['bad2'], 2)})" if aloe else "-") + " | "
                + (f"{up(rig['model_corners']['median_px'], 3)} / {up(rig['model_corners']['over3_percent'], 1)}"
                   if rig else "-") + " | "
                + " / ".join(up(f['model']['flicker_textured_percent'], 2) if f else "-" for f in flick) + " | "
                + (" / ".join(up(noise[k], 2) for k in sorted(noise, key=float)) if noise else "-") + " |")
    return out + [""]


def stream_section() -> list[str]:
    """``python -m bench.stream``: a stream against one POST per frame, the prior's flicker and lag."""
    d = _result("stream")
    if d is None:
        return []
    t = d["time"]
    rows = d["flicker_textured_percent"]
    out = ["### Streams", "",
           f"`{d['command']}` (the real service and client, default settings, tiny): {d['frames']} frames of a static "
           f"640x480 camera (jitter and sigma-2 noise per frame) take {up(t['stream_total_s'], 2)} s through one "
           f"`/v1/stream` session against {down(t['post_total_s'], 2)} s as one POST per frame: "
           f"{up(t['stream_over_post'], 2)}x ({down(t['stream_fps'], 2)} against {up(t['post_fps'], 2)} frames per "
           f"second; {up(t['stream_latency_ms'], 0)} ms from sending a frame to its answer with two in flight, "
           f"{up(t['post_latency_ms'], 0)} ms per POST). The first frame equals the POST answer on "
           f"{down(d['first_frame_within_0.01px_percent'], 3)} % of pixels (within 0.01 px).", "",
           "Textured pixels moving by more than 1 px between frames on each real pair's jittered, noisy static "
           "sequence, through the stream:", "",
           "| pair | without the prior % | with the prior % | SGBM 3-way % |", "| --- | --- | --- | --- |"]
    out += [f"| {r['pair']} | {up(r['no_prior'], 2)} | {up(r['prior'], 2)} | {down(r['sgbm'], 2)} |" for r in rows]
    out += ["", "The generator's moving sequences (camera and objects moving, ground truth every frame, sigma-2 noise): "
            "per sequence, the worst frame's bad-2 through the stream minus the same frame sent alone: "
            + ", ".join(f"{up(m['worst_bad2_points_over_single'], 2)} (mean {up(m['mean_bad2_points_over_single'], 2)})"
                        for m in d["moving"]) + " points.", "", _targets(d["targets"]), ""]
    return out


def gate_section() -> list[str]:
    d = _result("wide_range_gate")
    if d is None:
        return []
    s = d["summary"]
    return [f"The wide-range pass's gate, `{d['command']}` ({d['model']}, {d['threads']} threads): the rig's "
            f"{s['rig_pairs']} pairs run the half pass {s['rig_pairs_with_half_pass']} times; {s['skipped_pairs']} of "
            f"{s['pairs']} pairs (the rig's, Aloe, synthetic test pairs) skip it; at most "
            f"{up(s['worst_differ_percent'], 3)} % of a pair's pixels differ by more than 0.5 px from always running "
            f"it; synthetic EPE {up(s['synthetic_epe_always'], 4)} px always, {up(s['synthetic_epe_gated'], 4)} px "
            f"gated; on the skipped pairs {down(s['skipped_always_ms'], 1)} ms per pair always, "
            f"{up(s['skipped_gated_ms'], 1)} ms gated.", ""]


def service_section() -> list[str]:
    d = _result("service")
    if d is None:
        return []
    raw = d["raw"]
    out = [f"Service vs raw onnxruntime, `make bench` / `python -m bench.service` ({d['model']}, 640x480, "
           f"{d['threads']} threads): raw run (the service's runtime, no HTTP) p50 {up(raw['infer']['p50_ms'], 1)} ms, "
           "codec (two PNG decodes + "
           f"16-bit PNG encode) p50 {up(raw['codec']['p50_ms'], 1)} ms, raw sequential throughput "
           f"{down(raw['throughput_rps'], 2)} pairs/s.", "",
           "| concurrency | ok | errors | p50 ms | p95 ms | p99 ms | pairs/s | p50 / (raw + codec) | throughput / raw "
           "| p99 / p50 |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for lv in d["levels"]:
        out.append(f"| {lv['concurrency']} | {lv['ok']} | {sum(lv['errors'].values())} | {up(lv['p50_ms'], 1)} | "
                   f"{up(lv['p95_ms'], 1)} | {up(lv['p99_ms'], 1)} | {down(lv['throughput_rps'], 2)} | "
                   f"{up(lv['p50_over_raw_plus_codec'], 2)} | {down(lv['throughput_over_raw'], 2)} | "
                   f"{up(lv['p99_over_p50'], 2)} |")
    out += ["", _targets(d["targets"])]
    return out + [""]


def peers_section() -> list[str]:
    d = _result("peers")
    if d is None:
        return []
    out = [f"Against a peer serving the same ONNX, `python -m bench.peers --record` ({d['peer']}, one worker, no "
           f"batching, OpenCV decode and encode; {d['model']}, 640x480 multipart PNGs in, 16-bit PNG out, "
           f"{d['threads']} threads each, {d['rounds']} interleaved rounds, loopback; largest difference between "
           f"the two answers {up(d['max_abs_diff_px'], 4)} px, at near-tie pixels of the stage). BentoML runs "
           "the graph implementations of the pipeline in order (`model.onnx`, the network, then `model.stage.onnx`), "
           "as a team given our ONNX would, in one pass; ours runs the native steps, as it does on every CPU, "
           "with the wide-range pass. Throughput is the median of the rounds, p99 the worst round's:", "",
           "| concurrency | ours pairs/s | BentoML pairs/s | ours / BentoML | ours p99 ms | BentoML p99 ms |",
           "| --- | --- | --- | --- | --- | --- |"]
    for lv in d["levels"]:
        o, b = lv["ours"], lv["bentoml"]
        out.append(f"| {lv['concurrency']} | {down(o['throughput_rps'], 2)} | {up(b['throughput_rps'], 2)} | "
                   f"{down(lv['throughput_ratio'], 2)} | {up(o['p99_ms'], 1)} | {down(b['p99_ms'], 1)} |")
    out += ["", _targets(d["targets"])]
    return out + [""]


def soak_section() -> list[str]:
    d = _result("soak")
    if d is None:
        return []
    codes = ", ".join(f"{k}: {v}" for k, v in sorted(d["codes"].items()))
    return [f"Soak, `python -m bench.soak --record`: {d['seconds'] / 60:g} minutes at concurrency {d['concurrency']}, "
            f"sizes {', '.join(f'{w}x{h}' for h, w in d['sizes'])}, every format of /v1/disparity, /v1/depth and "
            f"/v1/pointcloud in turn. Answers {codes}; p50 {up(d['latency']['p50_ms'], 0)} ms, p99 "
            f"{up(d['latency']['p99_ms'], 0)} ms. Server RSS {up(d['rss_mb_after_warmup'], 0)} MB after warm-up, "
            f"{up(d['rss_mb_last'], 0)} MB at the end ({up(100 * d['rss_growth'], 1)} %), at most "
            f"{up(d['rss_mb_max'], 0)} MB. " + _targets(d["targets"]), ""]


def quantization_section() -> list[str]:
    d = _result("quantize")
    if d is None or "variants" not in d:
        return []
    first = next(iter(d["variants"].values()))
    data = [k for k, v in first.items() if isinstance(v, dict)]  # the scored data sets
    out = [f"Reduced precision, `{d['command']}` ({d['model']}, 640x480, {d['threads']} threads, latency rounds "
           f"interleaved with the float model; int8 calibrated on {d['calibration']}). Drift = the variant's "
           "metric minus the float model's on the same pairs; the budget to ship one is "
           f"{_faster(d['budget'])} and at most +{d['budget']['epe_px']} px EPE and "
           f"+{d['budget']['bad2_points']} points bad-2 on every set:", "",
           "| variant | ms per pair | x float speed | " + " | ".join(f"{k} EPE / bad-2 drift" for k in data)
           + " | within budget |", "| --- " * (4 + len(data)) + "|"]
    for name, v in d["variants"].items():
        drifts = " | ".join("-" if name == "fp32" else f"{v[k]['epe_drift']:+.3f} / {v[k]['bad2_drift']:+.2f}" for k in data)
        verdict = "-" if name == "fp32" else ("yes" if v["within_budget"] else "no")
        out.append(f"| {name} | {up(v['latency_ms'], 1)} | {down(v['speedup'], 2)} | {drifts} | {verdict} |")
    probe = d["precision_probe"]
    kinds = []
    for k in ("fp32", "fp16", "bf16"):
        r = probe[k]
        kinds.append(f"{k} {up(r['median_ms'], 1)} ms" if r["runs"] else f"{k} refused ({r['error']})")
    out += ["", f"One Conv ({probe['conv']}, {probe['threads']} threads) on onnxruntime's CPU provider: "
            + "; ".join(kinds) + ".", "", f"Verdict: {d['verdict']}.", ""]
    return out


def deploy_section() -> list[str]:
    d = _result("deploy")
    if d is None:
        return []
    img = d["image"]
    out = [f"Deployment, `python deploy/rollout_check.py --record` (what `make deploy-test` runs): the image "
           f"({up(img['size_mb'], 1)} MB on base `{img['base']}`, uid {img['uid']}, no pip, no torch), two compose "
           f"replicas and nginx on loopback, {d['clients']} clients posting the 320x277 sample pair through nginx; "
           "lost = no HTTP answer, or one other than 200 and 503:", "",
           "| phase | sent | 200 | 503 | lost |", "| --- | --- | --- | --- | --- |"]
    titles = {"steady": "steady", "rolling-restart": "rolling restart (each replica: docker stop -t 40, start, ready)",
              "hard-kill": "hard kill of one replica (docker kill, then start)"}
    for key, title in titles.items():
        p = d["phases"].get(key, {})
        out.append(f"| {title} | {p.get('sent', 0)} | {p.get('200', 0)} | {p.get('503', 0)} | {p.get('lost', 0)} |")
    stops = ", ".join(f"{up(r['stop_s'], 1)} s (exit {r['exit_code']})" for r in d["restarts"])
    out += ["", f"`docker stop` of each replica: {stops}."]
    st = d.get("stream")
    if st:
        out += ["", f"One `StereoClient.stream` session through nginx from the steady phase to the end of the rolling "
                    f"restart: {st['sent']} frames sent, {st['answered']} answered, {st['dropped']} dropped"
                    + (f", ended by {st['error']}" if st.get("error") else "") + " (each drained replica closed it "
                    "with 1012 after answering what it had received; the client reopened it on the other)."]
    return out + [""]


def render() -> str:
    """The benchmarks page (docs/benchmarks.md) between its markers."""
    body = ["# Benchmarks", "", "Measured on the 2-core development machine; every number below is read from the "
            "file the quoted command wrote (`python -m bench.report --write` renders this page), rounded against us: "
            "our errors, times and ratios up, SGBM's errors and times and our throughput down.", ""]
    body += accuracy_section() + profiles_section() + stream_section() + latency_section() + sizes_section()
    body += gate_section()
    body += quantization_section() + service_section() + peers_section()
    body += soak_section()
    body += deploy_section()
    body += _figures()
    body = [line.replace("](docs/", "](") for line in body]
    return "\n".join([START, *body, END])


def _figures() -> list[str]:
    body: list[str] = []
    if (ROOT / "docs/page.png").exists():
        body += ["The page at `GET /` (headless Chromium, `tests/test_live_clients.py::test_page_in_headless_chromium`, "
                 "which writes `runs/page.png`): the bundled sample pair, its disparity and confidence, and the "
                 "Server-Timing breakdown, through `POST /v2/models/{name}/infer`.", "", "![page](docs/page.png)", ""]
    if (ROOT / "docs/preview-aloe.png").exists():
        body += ["The real validation pair (`dbstereo preview --model model_store/dbstereo-tiny --data "
                 "middlebury:../shared/realval/middlebury --pairs 1 --output docs/preview-aloe.png`): left | ground "
                 "truth | dbstereo-tiny | SGBM 3-way | error (0-8 px, green to red).", "",
                 "![aloe](docs/preview-aloe.png)", ""]
    if (ROOT / "docs/preview.png").exists():
        body += ["Preview (`dbstereo preview --model model_store/dbstereo-tiny --data synthetic --output docs/preview.png`):"
                 " left | ground truth | dbstereo-tiny | SGBM 3-way | error (0-8 px, green to red).", "",
                 "![preview](docs/preview.png)", ""]
    if (ROOT / "docs/preview-photos.png").exists():
        body += ["On scenes built only from ordinary photographs (`dbstereo preview --model model_store/dbstereo-tiny"
                 " --data photos --output docs/preview-photos.png`):", "",
                 "![photos](docs/preview-photos.png)", ""]
    if (ROOT / "docs/preview-s-photos.png").exists():
        body += ["dbstereo-s on the same photograph scenes (`dbstereo preview --model model_store/dbstereo-s --data photos"
                 " --output docs/preview-s-photos.png`):", "", "![photos, s](docs/preview-s-photos.png)", ""]
    return body


SUMMARY_START, SUMMARY_END = "<!-- summary -->", "<!-- /summary -->"


def render_summary() -> str:
    """The README's short results: real data first, SGBM beside it, then latency."""
    cards = [Manifest.read(p) for p in sorted((ROOT / "model_store").glob("*/model.json"))]
    out = ["| model | Aloe EPE px | Aloe bad-2 % | rig corners: median px | rig corners > 3 px % | synthetic test EPE px |",
           "| --- | --- | --- | --- | --- | --- |"]
    sgbm = {}
    for man in cards:
        aloe = next((r for k, r in man.metrics.items() if "middlebury" in k and "model" in r), None)
        rig = next((r for r in man.metrics.values() if "model_corners" in r), None)
        syn = next((r for k, r in man.metrics.items() if k.startswith("synthetic-test") and "model" in r), None)
        cells = [up(aloe["model"]["epe"], 2) if aloe else "-", up(aloe["model"]["bad2"], 1) if aloe else "-",
                 up(rig["model_corners"]["median_px"], 2) if rig else "-",
                 up(rig["model_corners"]["over3_percent"], 1) if rig else "-", up(syn["model"]["epe"], 2) if syn else "-"]
        out.append(f"| {man.name} {man.version} | " + " | ".join(cells) + " |")
        if aloe and "sgbm_filled" in aloe:
            sgbm["aloe"] = aloe["sgbm_filled"]
        if rig and "sgbm_corners" in rig:
            sgbm["rig"] = rig["sgbm_corners"]
        if syn and "sgbm_filled" in syn:
            sgbm["syn"] = syn["sgbm_filled"]
    a, r, y = sgbm.get("aloe"), sgbm.get("rig"), sgbm.get("syn")
    out.append("| OpenCV SGBM 3-way | " + " | ".join([
        down(a["epe"], 2) if a else "-", down(a["bad2"], 1) if a else "-", down(r["median_px"], 2) if r else "-",
        down(r["over3_percent"], 1) if r else "-", down(y["epe"], 2) if y else "-"]) + " |")
    out += ["", "Aloe: Middlebury 2006, half size (SGBM's holes filled); rig: OpenCV's stereo calibration sample, "
                "a chessboard 0.4-0.8 m from an 8 cm baseline (SGBM's holes count as errors); synthetic: the project's "
                "test split, 200 pairs at 384x768. Commands beside every number: [benchmarks](docs/benchmarks.md)."]
    stable = []
    for man in cards:
        for key, res in man.metrics.items():
            if "frames" in res and _is_real(key.removeprefix("stability:")):
                m, g = res["model"], res["sgbm"]
                noise = m.get("noise_bad2", {})
                text = (f"{man.name} on `{key.removeprefix('stability:').split(':')[0]}` "
                        f"{up(m['flicker_textured_percent'], 2)} % (SGBM {down(g['flicker_textured_percent'], 2)} %)")
                if noise:
                    gn = g.get("noise_bad2", {})
                    text += ", bad-2 at sigma 0 / 2 / 4 " + " / ".join(up(noise[k], 2) for k in sorted(noise, key=float))
                    text += " % (SGBM " + " / ".join(down(gn[k], 2) for k in sorted(gn, key=float)) + " %)"
                    if res.get("noise_draws", 1) > 1:
                        text += f", each the mean of {res['noise_draws']} draws of the noise"
                stable.append(text)
    if stable:
        out += ["", "Stability on a static scene with whole-pixel jitter and fresh sensor noise (sigma 2) every frame "
                "(`dbstereo evaluate --data stability:SPEC --baseline sgbm`): textured pixels moving by more than 1 px "
                "between frames, " + "; ".join(stable) + "."]
    lat = _result("latency")
    if lat:
        res = lat["results"]
        sg = res.get("opencv-sgbm-3way", {}).get("median_ms")
        parts = [f"{k} {up(v['median_ms'], 1)} ms ({up(v['ratio_to_sgbm'], 2)}x SGBM)" for k, v in res.items()
                 if not k.startswith("opencv")]
        if parts and sg:
            out += ["", "Latency per pair at 640x480 on 2 CPU threads (`python -m bench.latency`, one interleaved run): "
                    + ", ".join(parts) + f"; OpenCV SGBM 3-way {down(sg, 1)} ms."]
    sizes = _result("latency_sizes")
    if sizes:
        rows = {tuple(r["size"]): r for r in sizes["results"]}
        picked = [rows[k] for k in ((480, 752), (720, 1280)) if k in rows] or sizes["results"][:2]
        cells = []
        for r in picked:
            h, w = r["size"]
            models = [f"{k} {up(v['median_ms'], 1)} ms ({up(v['ratio_to_sgbm'], 2)}x)" for k, v in r.items()
                      if k.startswith("dbstereo")]
            cells.append(f"at {w}x{h} " + ", ".join(models) + f", SGBM {down(r['opencv-sgbm-3way']['median_ms'], 1)} ms")
        out += ["", f"At camera sizes (`{sizes['command']}`, one interleaved run per size): " + "; ".join(cells) + "."]
    return "\n".join([SUMMARY_START, *out, SUMMARY_END])


def _replace(path: Path, start: str, end: str, text: str) -> None:
    cur = path.read_text() if path.exists() else f"{start}\n{end}\n"
    if start in cur and end in cur:
        cur = cur[: cur.index(start)] + text + cur[cur.index(end) + len(end):]
    else:
        cur = cur.replace(start, text, 1)
    path.write_text(cur)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--write", action="store_true", help="write docs/benchmarks.md and the README's summary")
    args = ap.parse_args()
    if not args.write:
        print(render())
        print(render_summary())
        return
    _replace(ROOT / "docs/benchmarks.md", START, END, render())
    _replace(ROOT / "README.md", SUMMARY_START, SUMMARY_END, render_summary())
    from service.problems import errors_table
    from service.settings import settings_table

    api = ROOT / "docs/api.md"
    _replace(api, "<!-- errors -->", "<!-- /errors -->", f"<!-- errors -->\n{errors_table()}\n<!-- /errors -->")
    text = api.read_text()
    head = text.index("| variable | default | meaning |")
    tail = text.index("\n\n", head) if "\n\n" in text[head:] else len(text)
    api.write_text(text[:head] + settings_table() + text[tail:])


if __name__ == "__main__":
    main()
