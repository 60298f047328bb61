"""The guided full-resolution stage's settings and fixed constants, apart from its kernels:
guided_kernels.py (numba, compiled on import) and guided_stage.py (which sets numba up first) both
read them, and the manifest asks ``supports`` without importing numba."""

from __future__ import annotations

from dataclasses import dataclass, fields

# The guided stage's fixed constants (GuidedMatching's defaults, which every export uses).
FILTER_RADIUS, FILTER_EPS = 4, 1e-4
GRADIENT_WEIGHT, MAX_INTENSITY, MAX_GRADIENT = 0.9, 1.0, 0.3
NORMALIZE_WINDOW, NORMALIZE_EPS = 15, 0.02
MIN_TEXTURE, TEXTURE_WINDOW = 0.02, 7


@dataclass(frozen=True)
class StageSettings:
    steps: tuple[int, ...]
    rounds: int
    radius: int
    prior_weight: float
    prior_cap: float | None
    # A neighbour's hypothesis must cost this much less than the pixel's own (0: plain argmin).
    switch_margin: float = 0.0
    # The Gaussian (sigma, px) the views are smoothed with before any cost (0: none).
    view_sigma: float = 0.0
    # 5x5 medians of the answer at the end (runtime/median_filter.py; 0: none).
    median_passes: int = 0
    # Half-resolution 5x5 medians where the left view is too flat for the stage (0: none).
    flat_median_passes: int = 0
    # The prior's weight where the texture mask is off (None: ``prior_weight`` everywhere).
    flat_prior_weight: float | None = None

    @classmethod
    def from_config(cls, cfg: dict) -> StageSettings:
        """The settings a variant config names (its ``guided_*`` and propagation fields)."""
        return cls.from_params({
            "steps": cfg["propagation_steps"], "rounds": cfg["propagation_rounds"], "radius": cfg["search_radius"],
            "prior_weight": cfg["guided_prior_weight"], "prior_cap": cfg.get("guided_prior_cap"),
            "switch_margin": cfg.get("guided_switch_margin", 0.0), "view_sigma": cfg.get("guided_view_sigma", 0.0),
            "median_passes": cfg.get("guided_median_passes", 0),
            "flat_median_passes": cfg.get("guided_flat_median_passes", 0),
            "flat_prior_weight": cfg.get("guided_flat_prior_weight")})

    @classmethod
    def from_params(cls, params: dict) -> StageSettings:
        """The settings from a pipeline step's params (their JSON form: a list of steps, numbers
        of any kind), each cast to its field's type: the one reading of a stored stage."""
        names = [f.name for f in fields(cls)]
        unknown, missing = sorted(set(params) - set(names)), [n for n in names[:4] if n not in params]
        if unknown or missing:
            raise ValueError(f"guided stage params: unknown {unknown}, missing {missing} (takes {names})")

        def optional(value: object) -> float | None:
            return None if value is None else float(value)  # type: ignore[arg-type]

        return cls(tuple(int(s) for s in params["steps"]), int(params["rounds"]), int(params["radius"]),
                   float(params["prior_weight"]), optional(params.get("prior_cap")),
                   float(params.get("switch_margin", 0.0)), float(params.get("view_sigma", 0.0)),
                   int(params.get("median_passes", 0)), int(params.get("flat_median_passes", 0)),
                   optional(params.get("flat_prior_weight")))

def supports(cfg: dict) -> bool:
    """Whether a manifest's variant config has a stage this module implements."""
    return (cfg.get("full_res_matching") == "guided" and int(cfg.get("search_radius", 0)) >= 1
            and int(cfg.get("guided_filter_subsample", 1)) == 2 and cfg.get("guided_filter_upsample") == "output")
