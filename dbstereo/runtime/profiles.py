"""Quality profiles: named ways to run one model folder's pipeline, so a caller trades accuracy
for time without another model (``quality=fast|balanced|best`` on every route).

Why here and not in the service: a profile is a property of the pipeline (which blocks run, at
which resolution), and ``dbstereo evaluate``, the benches and the service must run the same
function for the same name. Each profile says:

- ``network_resolution``: the network on the working resolution, or on views downsampled 2x
  (a quarter of the work; its cost volume then reaches twice as far, so no wide-range pass);
- ``network_phases``: the phases of its grid the network runs at (grid_phases.py), None for
  the manifest's ``network_phases``;
- ``wide_range``: the manifest's pass as it is, its gate (wide_range.py: run only where the full
  pass shows near evidence), or off;
- ``stage`` / ``stage_resolution``: which stage block refines (``stage``; ``half_stage``, one
  propagation round; ``deep_stage``, more rounds; or none), at the working resolution or at the
  network's;
- ``left_right``: a left-right check after it (left_right.py): the pair as the right camera
  sees it through the same blocks, and the left answer's occluded pixels filled from the
  background (twice the work; ``best`` has it);
- ``sgbm_fallback``: SGBM's answer where the network's confidence is low and a strict SGBM
  answers near it (sgbm_fallback.py), last.

``balanced`` is the default, the folder's pipeline with the fallback added (tiny 3.15.0, s
2.18.0); a request without ``quality`` gets it. Torch-free: the service validates manifests
with these classes.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict

from .pipeline import Pipeline

QUALITIES = ("fast", "balanced", "best")
DEFAULT_QUALITY = "balanced"
StageBlock = Literal["stage", "half_stage", "deep_stage"]


class Profile(BaseModel):
    """How one quality runs the folder's blocks, and what it measured (``metrics``: accuracy by
    evaluation key, as the manifest's own ``metrics``; ``latency``: bench.profiles)."""

    model_config = ConfigDict(extra="forbid")

    description: str
    network_resolution: Literal["full", "half"] = "full"
    network_phases: Literal[1, 2] | None = None
    wide_range: Literal["manifest", "gated", "off"] = "manifest"
    stage: StageBlock | None = "stage"
    stage_resolution: Literal["full", "network"] = "full"
    left_right: bool = False
    sgbm_fallback: bool = False
    metrics: dict[str, Any] = {}
    latency: dict[str, Any] = {}

    def check(self, name: str, pipeline: Pipeline) -> None:
        """The blocks this profile names exist in the pipeline: refused at load, not per request."""
        if self.stage is not None and getattr(pipeline, self.stage) is None:
            raise ValueError(f"profile {name!r} refines with {self.stage!r}, which the pipeline has no block for")


_FALLBACK_NOTE = "; where the network is unsure, a strict SGBM's answer near it"


def standard_profiles(pipeline: Pipeline, confidence: bool = True) -> dict[str, Profile]:
    """The profiles a folder offers where its manifest lists none (folders written before
    profiles), and the ones ``dbstereo export`` writes; ``confidence``: whether the model has a
    confidence output, which the SGBM fallback needs:

    - ``fast``: the network (one phase of its grid) and the stage on views downsampled 2x, the
      answer upsampled (``python -m bench.profiles``: at 640x480 about a quarter of
      ``balanced``'s time; with the stage at full resolution instead, 1.6x fast's time for no
      better bad-2 on Aloe); no fallback, whose SGBM would add most of fast's time again;
    - ``balanced``: the network at the manifest's ``network_phases``, the wide-range pass, the
      stage, and SGBM's answer where the network is unsure (sgbm_fallback.py: on tiny 3.14.0 it
      took Aloe bad-2 from 10.67 to 9.83 %, bad-1 from 15.92 to 14.62 % and textured flicker from
      3.65 to 3.08 %, the card commands rerun; docs/experiments.md);
    - ``best``: ``balanced`` with the ``deep_stage`` block (more propagation rounds), where the
      folder has one, and the left-right check (left_right.py: twice the work; on tiny 3.13.0's
      balanced it took Aloe bad-2 from 10.67 to 10.04 % and bad-1 from 15.92 to 14.68 %, with
      flicker within 0.05 points and EPE 0.07 px higher, docs/experiments.md).
    """
    stage: StageBlock | None = "stage" if pipeline.stage is not None else None
    profiles = {
        "fast": Profile(description="network (one phase of its grid) and stage at half the working resolution, "
                                    "no wide-range pass; upsampled to the request's size", network_resolution="half",
                        network_phases=1, wide_range="off", stage=stage, stage_resolution="network"),
        "balanced": Profile(description="the default: network and stage at the working resolution, with the "
                                        "manifest's wide-range pass" + (_FALLBACK_NOTE if confidence else ""), stage=stage,
                            sgbm_fallback=confidence),
    }
    if pipeline.deep_stage is not None:
        profiles["best"] = Profile(description="balanced, with more propagation rounds in the full-resolution "
                                               "stage and a left-right check: the pixels the right camera "
                                               "cannot see take the background's disparity, confidence 0"
                                               + (_FALLBACK_NOTE if confidence else ""),
                                   stage="deep_stage", left_right=True, sgbm_fallback=confidence)
    return profiles


def profiles_for(pipeline: Pipeline, previous: dict[str, Profile] | None = None, confidence: bool = True
                 ) -> dict[str, Profile]:
    """The standard profiles of a (re-)exported pipeline, each keeping what ``previous`` measured
    where its definition is unchanged (a re-export of the same weights and blocks)."""
    out = standard_profiles(pipeline, confidence)
    for name, profile in out.items():
        old = (previous or {}).get(name)
        if old is not None and old.model_dump(exclude={"metrics", "latency"}) == profile.model_dump(
                exclude={"metrics", "latency"}):
            out[name] = profile.model_copy(update={"metrics": old.metrics, "latency": old.latency})
    return out
