"""The guided full-resolution stage's settings and fixed constants, apart from its kernels:
guided_kernels.py (numba, compiled on import) and guided_stage.py (which sets numba up first) both
read them, and the manifest asks ``supports`` without importing numba."""

from __future__ import annotations

from dataclasses import MISSING, dataclass, fields

# The guided stage's fixed constants (GuidedMatching's defaults, which every export uses).
FILTER_RADIUS, FILTER_EPS = 4, 1e-4
GRADIENT_WEIGHT, MAX_INTENSITY, MAX_GRADIENT = 0.9, 1.0, 0.3
NORMALIZE_WINDOW, NORMALIZE_EPS = 15, 0.02
MIN_TEXTURE, TEXTURE_WINDOW = 0.02, 7
# The soft census (net/census.py; natively in guided_kernels.py): per pixel,
# clip((n(p + o) - n(p)) / CENSUS_THRESHOLD, -1, 1) for each offset o (dy, dx), n the
# contrast-normalised grey view (in units of its local std);
# the cost is the mean absolute difference of the two views' codes times CENSUS_SCALE, which
# puts it on the intensity and gradient cost's scale (so the prior's weights keep their sense).
CENSUS_OFFSETS = tuple((dy, dx) for dy in (-2, 0, 2) for dx in (-2, 0, 2) if (dy, dx) != (0, 0))
CENSUS_THRESHOLD, CENSUS_SCALE = 0.5, 0.3
# The weighted median's samples (runtime/weighted_median.py), (dy, dx): every second pixel of the
# diamond |dy| + |dx| <= WEIGHTED_MEDIAN_RADIUS, 13 of them.
WEIGHTED_MEDIAN_RADIUS = 4
WEIGHTED_MEDIAN_OFFSETS = tuple((dy, dx) for dy in range(-WEIGHTED_MEDIAN_RADIUS, WEIGHTED_MEDIAN_RADIUS + 1, 2)
                                for dx in range(-WEIGHTED_MEDIAN_RADIUS, WEIGHTED_MEDIAN_RADIUS + 1, 2)
                                if abs(dy) + abs(dx) <= WEIGHTED_MEDIAN_RADIUS)
# ... applied where the samples span at least this many px (elsewhere it would move them less).
WEIGHTED_MEDIAN_MIN_RANGE = 0.5


def weight_scale(sigma: float) -> float:
    """c in the weighted median's weight (1 - c d^2)^16, clamped at 0, of a grey difference d:
    exp(-d^2 / (2 sigma^2)) to within 0.02 everywhere (the limit (1 - x/n)^n -> exp(-x) at
    n = 16), and 0 past 5.7 sigma."""
    return 1.0 / (32.0 * sigma * sigma)


def _optional_float(value: object) -> float | None:
    return None if value is None else float(value)  # type: ignore[arg-type]


def _flag(value: object) -> bool:
    """A switch from its JSON form or a command line's (true/false, 1/0): not ``bool()``, which
    reads the string "false" as True."""
    if isinstance(value, bool):
        return value
    if isinstance(value, int | float) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false", "1", "0"):
        return value.strip().lower() in ("true", "1")
    raise ValueError(f"a switch is true or false (1 or 0), not {value!r}")


@dataclass(frozen=True)
class StageSettings:
    steps: tuple[int, ...]
    rounds: int
    radius: int
    prior_weight: float
    prior_cap: float | None = None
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
    # The search's parabola refines the pixel's own disparity too where it wins (False: kept).
    centre_refine: bool = False
    # Image-guided weighted medians of the answer at the very end (runtime/weighted_median.py; 0:
    # none), their weights a Gaussian of this sigma on the grey guide's difference (in [0, 1]).
    weighted_median_passes: int = 0
    weighted_median_sigma: float = 0.063
    # The soft census's share of the per-pixel cost (net/census.py; 0: intensity and gradient
    # alone).
    census_weight: float = 0.0

    @classmethod
    def from_config(cls, cfg: dict) -> StageSettings:
        """The settings a variant config names (``CONFIG_KEYS``; absent keys keep the defaults)."""
        return cls.from_params({param: cfg[key] for key, param in CONFIG_KEYS.items() if key in cfg})

    @classmethod
    def from_params(cls, params: dict) -> StageSettings:
        """The settings from a pipeline step's params (their JSON form: a list of steps, numbers
        of any kind), each cast to its field's type (``CASTS``): the one reading of a stored stage."""
        fs = fields(cls)
        required = [f.name for f in fs if f.default is MISSING]
        unknown, missing = sorted(set(params) - set(CASTS)), [n for n in required if n not in params]
        if unknown or missing:
            raise ValueError(f"guided stage params: unknown {unknown}, missing {missing} "
                             f"(takes {[f.name for f in fs]})")
        return cls(**{name: CASTS[name](value) for name, value in params.items()})


# Each setting's cast from its JSON form, and the variant-config key that names it.
CASTS = {"steps": lambda v: tuple(int(s) for s in v), "rounds": int, "radius": int, "prior_weight": float,
         "prior_cap": _optional_float, "switch_margin": float, "view_sigma": float, "median_passes": int,
         "flat_median_passes": int, "flat_prior_weight": _optional_float, "centre_refine": _flag,
         "weighted_median_passes": int, "weighted_median_sigma": float,
         "census_weight": float}
CONFIG_KEYS = {"propagation_steps": "steps", "propagation_rounds": "rounds", "search_radius": "radius",
               "guided_prior_weight": "prior_weight", "guided_prior_cap": "prior_cap",
               "guided_switch_margin": "switch_margin", "guided_view_sigma": "view_sigma",
               "guided_median_passes": "median_passes", "guided_flat_median_passes": "flat_median_passes",
               "guided_flat_prior_weight": "flat_prior_weight", "guided_centre_refine": "centre_refine",
               "guided_weighted_median_passes": "weighted_median_passes",
               "guided_weighted_median_sigma": "weighted_median_sigma",
               "guided_census_weight": "census_weight"}


def supports(cfg: dict) -> bool:
    """Whether a manifest's variant config has a stage this module implements."""
    return (cfg.get("full_res_matching") == "guided" and int(cfg.get("search_radius", 0)) >= 1
            and int(cfg.get("guided_filter_subsample", 1)) == 2 and cfg.get("guided_filter_upsample") == "output")
