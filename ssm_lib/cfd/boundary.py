"""Boundary conditions of a CFD case from its outlet geometry: the inlet flow, the outlet flow split
by Murray's law, and a three-element Windkessel per outlet. All in SI units (m3/s, Pa s/m3, m3/Pa).

Formulas and sources (README "CFD cases" repeats them):

- **Inlet flow**: steady, ``Q`` = 5 L/min by default (a resting adult cardiac output), all of it
  through the aortic root (the coronary flow is not taken off).
- **Murray's law** (Murray 1926, "The physiological principle of minimum work. I. The vascular
  system and the cost of blood volume", PNAS 12:207-214): at minimum work the flow of a vessel goes
  with the cube of its radius, so outlet i takes ``Q_i = Q r_i^3 / sum_j r_j^3``, with ``r_i`` the
  outlet's equivalent radius ``sqrt(A_i / pi)``.
- **Three-element Windkessel** (Westerhof, Lankhaar and Westerhof 2009, "The arterial Windkessel",
  Med Biol Eng Comput 47:131-141): per outlet a proximal resistance ``Rp`` in series with a
  compliance ``C`` in parallel with a distal resistance ``Rd``. The totals: ``R_total = P_mean / Q``
  (the mean arterial pressure over the flow; ``P_mean`` 93 mmHg by default, diastolic plus a third
  of the pulse pressure of 120/80) and ``C_total`` (1.5 mL/mmHg by default, an adult value in the
  1-2 mL/mmHg range that Westerhof et al. review). Split by outlet area ``A_i`` over
  ``A = sum_j A_j`` (``split="area"``): ``R_i = R_total A / A_i`` (the outlets in parallel give
  back ``R_total``) and ``C_i = C_total A_i / A`` (the compliances add up to ``C_total``);
  ``Rp_i = f R_i`` and ``Rd_i = (1 - f) R_i`` with ``f`` = 0.1 by default (the characteristic
  impedance is about 5-10 % of the peripheral resistance, Westerhof et al. 2009). With
  ``split="murray"`` the resistances are ``R_i = P_mean / Q_i`` instead, so that the steady flows of
  the Windkessels are Murray's; the compliances stay split by area.

These are defaults to start from, not a patient's physiology: set them for the study.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["MMHG", "murray_split", "windkessel", "boundary_conditions"]

#: one mmHg in Pa
MMHG = 133.322387415


def murray_split(flow: float, radii: Sequence[float]) -> np.ndarray:
    """Outlet flows by Murray's law: ``flow * r_i^3 / sum r_j^3`` (they sum to ``flow``)."""
    r3 = np.asarray(radii, dtype=np.float64) ** 3
    if (r3 <= 0).any() or not np.isfinite(r3).all():
        raise ValueError(f"outlet radii must be positive, got {list(radii)}")
    return flow * r3 / r3.sum()


def windkessel(
    areas: Sequence[float],
    total_resistance: float,
    total_compliance: float,
    proximal_fraction: float = 0.1,
    flows: Sequence[float] | None = None,
    mean_pressure: float | None = None,
) -> list[dict]:
    """Three-element Windkessel parameters per outlet (``Rp``, ``C``, ``Rd``; SI units).

    The resistance ``R_i = Rp_i + Rd_i`` is ``total_resistance * sum(A) / A_i``, or, when
    ``flows`` and ``mean_pressure`` are given, ``mean_pressure / flow_i``; the compliance is
    ``total_compliance * A_i / sum(A)``."""
    a = np.asarray(areas, dtype=np.float64)
    if (a <= 0).any():
        raise ValueError(f"outlet areas must be positive, got {a.tolist()}")
    if not 0.0 <= proximal_fraction < 1.0:
        raise ValueError(f"proximal_fraction must be in [0, 1), got {proximal_fraction}")
    if flows is None:
        r = total_resistance * a.sum() / a
    else:
        r = float(mean_pressure) / np.asarray(flows, dtype=np.float64)
    c = total_compliance * a / a.sum()
    return [
        {
            "R_proximal": float(proximal_fraction * ri),
            "C": float(ci),
            "R_distal": float((1.0 - proximal_fraction) * ri),
            "time_constant_s": float((1.0 - proximal_fraction) * ri * ci),
        }
        for ri, ci in zip(r, c, strict=True)
    ]


def boundary_conditions(
    outlets: Sequence[dict],
    inlet_flow_l_min: float = 5.0,
    mean_pressure_mmhg: float = 93.0,
    total_compliance_ml_mmhg: float = 1.5,
    proximal_fraction: float = 0.1,
    split: str = "area",
) -> dict:
    """The case's boundary conditions, as written to ``case.json``.

    Parameters
    ----------
    outlets : sequence of dict
        One per outlet: ``name``, ``id`` (its CellEntityIds value) and ``area_mm2``.
    inlet_flow_l_min, mean_pressure_mmhg, total_compliance_ml_mmhg, proximal_fraction, split
        See the module docstring.
    """
    if inlet_flow_l_min <= 0:
        raise ValueError(f"inlet_flow_l_min must be positive, got {inlet_flow_l_min}")
    if split not in ("area", "murray"):
        raise ValueError(f"split must be 'area' or 'murray', got {split!r}")
    q = inlet_flow_l_min * 1e-3 / 60.0  # m3/s
    areas = np.array([o["area_mm2"] for o in outlets], dtype=np.float64) * 1e-6  # m2
    radii = np.sqrt(areas / np.pi)
    flows = murray_split(q, radii)
    p_mean = mean_pressure_mmhg * MMHG
    r_total = p_mean / q
    c_total = total_compliance_ml_mmhg * 1e-6 / MMHG
    wk = windkessel(
        areas,
        r_total,
        c_total,
        proximal_fraction,
        flows=flows if split == "murray" else None,
        mean_pressure=p_mean,
    )
    return {
        "units": {
            "flow": "m3/s",
            "resistance": "Pa s/m3",
            "compliance": "m3/Pa",
            "area": "m2",
            "radius": "m",
            "pressure": "Pa",
        },
        "inlet": {"name": "root", "type": "flow", "flow": q, "flow_l_min": inlet_flow_l_min},
        "mean_pressure": p_mean,
        "total_resistance": r_total,
        "total_compliance": c_total,
        "windkessel_split": split,
        "outlets": [
            {
                "name": o["name"],
                "id": int(o["id"]),
                "area": float(ai),
                "equivalent_radius": float(ri),
                "murray_flow": float(qi),
                "murray_fraction": float(qi / q),
                "windkessel": w,
            }
            for o, ai, ri, qi, w in zip(outlets, areas, radii, flows, wk, strict=True)
        ],
        "sources": {
            "murray": "Murray 1926, PNAS 12:207-214",
            "windkessel": "Westerhof, Lankhaar, Westerhof 2009, Med Biol Eng Comput 47:131-141",
        },
    }
