"""The band: median and 5-95 % interval of each number over the samples, and the Whitaker class
as a count. Pure functions on plain numbers; pressures in Pa and cmH2O, resistance in Pa.s/mL,
wall shear stress in Pa.

Each sample's value is the base solve's value times the sample's ratio to the reference (the
unperturbed surface on the samples' coarse mesh settings): value_i = base x q_i / q_ref.
Percentiles interpolate linearly between the sorted samples (numpy's default), so with K = 10
the 5 % point lies between the smallest two.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cfd import sweeps as sw

# the numbers of the base solve's summary.json that get a band (DESIGN.md section 3)
QUANTITIES = ("pressure_drop_Pa", "pressure_drop_cmH2O", "resistance_Pa_s_per_mL", "wss_mean_Pa", "wss_p99_Pa",
              "wss_max_Pa")
LOW_PCT, HIGH_PCT = 5.0, 95.0


def interval(values: Sequence[float]) -> dict[str, float]:
    """{"median", "p5", "p95", "min", "max"} of `values` (at least one finite number)."""
    x = np.asarray(values, dtype=float)
    low, median, high = np.percentile(x, [LOW_PCT, 50.0, HIGH_PCT])
    return {"median": float(median), "p5": float(low), "p95": float(high), "min": float(x.min()), "max": float(x.max())}


def scaled_values(base: float, reference: float, samples: Sequence[float]) -> list[float]:
    """base x q_i / q_ref for every sample q_i (module docstring); exactly `base` for q_i = q_ref."""
    return [base if q == reference else base * (q / reference) for q in samples]


def whitaker_counts(dp_at_10_cmH2O: Sequence[float]) -> dict[str, int]:
    """{class: count} of the samples' pressure drops at 10 mL/min, by `cfd.sweeps.whitaker_class`
    (Whitaker's 15 and 22 cmH2O)."""
    counts = {"unobstructed": 0, "equivocal": 0, "obstructed": 0}
    for dp in dp_at_10_cmH2O:
        counts[sw.whitaker_class(float(dp))] += 1
    return counts


def band_record(base: Mapping[str, float], reference: Mapping[str, float],
                samples: Sequence[Mapping[str, float]], inflow_mL_min: float) -> dict[str, Any]:
    """The band of every quantity of QUANTITIES that the base, the reference and every sample
    hold: {"quantities": {key: {"base", "reference_coarse", "samples", **interval}}, "whitaker":
    {...}}. The Whitaker reading scales each sample's pressure drop to 10 mL/min as Stokes flow
    does (linearly in the inflow)."""
    out: dict[str, Any] = {}
    for key in QUANTITIES:
        values = [s.get(key) for s in samples]
        if base.get(key) is None or not reference.get(key) or any(v is None for v in values):
            continue
        scaled = scaled_values(float(base[key]), float(reference[key]), [float(v) for v in values])
        out[key] = {"base": float(base[key]), "reference_coarse": float(reference[key]),
                    "samples_coarse": [float(v) for v in values], "samples": scaled, **interval(scaled)}
    whitaker = None
    if "pressure_drop_cmH2O" in out:
        at_10 = [v * sw.WHITAKER_FLOW_ML_MIN / inflow_mL_min for v in out["pressure_drop_cmH2O"]["samples"]]
        base_10 = out["pressure_drop_cmH2O"]["base"] * sw.WHITAKER_FLOW_ML_MIN / inflow_mL_min
        whitaker = {"flow_mL_min": sw.WHITAKER_FLOW_ML_MIN, "extrapolation": "Stokes: linear in the inflow",
                    "base_dp_cmH2O": base_10, "base_class": sw.whitaker_class(base_10),
                    "samples_dp_cmH2O": at_10, "counts": whitaker_counts(at_10), "of": len(at_10),
                    "thresholds_cmH2O": [sw.WHITAKER_UNOBSTRUCTED_CMH2O, sw.WHITAKER_OBSTRUCTED_CMH2O]}
    return {"quantities": out, "whitaker": whitaker}


def ratios(band: Mapping[str, Any], key: str = "pressure_drop_Pa") -> list[float]:
    """The samples' ratios to the base value of `key` (1 for a sample equal to it): what scales
    another reading of the same stage (e.g. the report's pressure-flow curve at 10 mL/min)."""
    q = band["quantities"][key]
    return [v / q["base"] for v in q["samples"]] if q["base"] else []
