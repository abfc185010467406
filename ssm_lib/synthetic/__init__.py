"""The embedded default data: synthetic aortas with their head vessels and their ground truth
(:mod:`~ssm_lib.synthetic.generator`), and the comparisons against it
(:mod:`~ssm_lib.synthetic.truth`)."""

from ssm_lib.synthetic.generator import (
    COHORT_FACTORS,
    FACTOR_RANGES,
    LABELS,
    AortaParams,
    Ostium,
    SyntheticAorta,
    VesselEnd,
    cohort_params,
    make_aorta,
    make_cohort,
    sample_ids,
)

__all__ = [
    "AortaParams",
    "SyntheticAorta",
    "Ostium",
    "VesselEnd",
    "COHORT_FACTORS",
    "FACTOR_RANGES",
    "LABELS",
    "make_aorta",
    "cohort_params",
    "make_cohort",
    "sample_ids",
]
