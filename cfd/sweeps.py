"""Sensitivity studies of a flow result: viscosity sweep, pressure-flow curve (a virtual
Whitaker test) and mesh convergence (Roache's grid convergence index).

Pure functions on numbers (and summary.json dictionaries); no files, no plotting.

Physics the report states next to these numbers: for steady Stokes flow with a prescribed
inflow the velocity field does not depend on the viscosity mu at all, while pressure and wall
shear stress are proportional to mu. A viscosity sweep of +-10 % therefore moves the
pressure drop and WSS by exactly +-10 % and the velocity by 0 % (up to solver tolerance);
deviations from that come only from inertia (Navier-Stokes) or from numerical error.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

CMH2O_PA = 98.0665  # 1 cmH2O in Pa (conventional value)
ML_MIN_TO_M3_S = 1e-6 / 60.0

# Whitaker RH, "Methods of assessing obstruction in dilated ureters", Br J Urol 1973;45:15-22:
# renal pelvic minus bladder pressure during perfusion at 10 mL/min.
WHITAKER_FLOW_ML_MIN = 10.0
WHITAKER_UNOBSTRUCTED_CMH2O = 15.0
WHITAKER_OBSTRUCTED_CMH2O = 22.0


# ----------------------------------------------------------------------------- summary access

def summary_value(summary: Mapping[str, Any], *names: str) -> float | None:
    """The first of `names` present in `summary` as a finite number, else None.

    Several names cover the small differences in key spelling between solver versions."""
    for name in names:
        value = summary.get(name)
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)) and math.isfinite(value):
            return float(value)
    return None


def faces_with_role(summary: Mapping[str, Any], role: str) -> dict[str, Mapping[str, Any]]:
    """The entries of `summary["faces"]` whose role is `role` (name -> entry)."""
    faces = summary.get("faces") or {}
    if isinstance(faces, list):  # tolerate a list of {name, ...}
        faces = {f.get("name", str(i)): f for i, f in enumerate(faces)}
    return {name: f for name, f in faces.items() if isinstance(f, Mapping) and f.get("role") == role}


def inflow_ml_min(summary: Mapping[str, Any]) -> float | None:
    """Total inflow in mL/min: the magnitude of the sum of inlet flows (the contract counts flow
    positive out of the domain, so inlet flows are negative; either sign is accepted)."""
    inlets = faces_with_role(summary, "inlet")
    flows = [summary_value(f, "flow_mL_min") for f in inlets.values()]
    if not flows or any(q is None for q in flows):
        return summary_value(summary, "flow_rate_mL_min", "inflow_mL_min")
    return abs(float(sum(flows)))


def outlet_mean_velocity_m_s(summary: Mapping[str, Any],
                             areas_mm2: Mapping[str, float] | None = None) -> float | None:
    """Mean velocity through the outlets (m/s) = total outlet flow / total outlet area.

    Areas come from the summary's faces, else from `areas_mm2` (faces.json)."""
    outlets = faces_with_role(summary, "outlet")
    if not outlets:
        return None
    flow = 0.0
    area = 0.0
    for name, face in outlets.items():
        q = summary_value(face, "flow_mL_min")
        a = summary_value(face, "area_mm2")
        if a is None and areas_mm2 is not None:
            a = areas_mm2.get(name)
        if q is None or a is None or a <= 0:
            return None
        flow += q
        area += a
    # (mL/min -> m^3/s) / (mm^2 -> m^2)
    return flow * ML_MIN_TO_M3_S / (area * 1e-6)


def velocity_mean(summary: Mapping[str, Any]) -> float | None:
    """Mean velocity magnitude (m/s): the solver's volume mean if written, else the outlet mean."""
    value = summary_value(summary, "velocity_mean_m_s", "velocity_mean", "mean_velocity_m_s")
    return value if value is not None else outlet_mean_velocity_m_s(summary)


# Quantities compared in a viscosity sweep: label -> how to read it from a summary.
SWEEP_QUANTITIES: dict[str, Any] = {
    "pressure drop": lambda s: summary_value(s, "pressure_drop_Pa"),
    "mean velocity": velocity_mean,
    "max velocity": lambda s: summary_value(s, "velocity_max_m_s", "velocity_max"),
    "mean WSS": lambda s: summary_value(s, "wss_mean_Pa"),
    "99th-percentile WSS": lambda s: summary_value(s, "wss_p99_Pa"),
}
# Exponent k of the Stokes scaling q ~ mu^k at fixed inflow.
STOKES_EXPONENT = {"pressure drop": 1, "mean velocity": 0, "max velocity": 0, "mean WSS": 1,
                   "99th-percentile WSS": 1}


# ----------------------------------------------------------------------------- viscosity sweep

@dataclass(frozen=True)
class SweepRow:
    """One swept case against the reference: value in Pa.s, deviations as fractions."""

    viscosity_Pa_s: float
    relative_change_viscosity: float
    deviation: dict[str, float | None]        # (q - q_ref) / q_ref per quantity
    stokes_prediction: dict[str, float]       # (mu/mu_ref)^k - 1 per quantity


def relative_deviation(value: float | None, reference: float | None) -> float | None:
    """(value - reference) / |reference|, or None when either is missing or the reference is 0."""
    if value is None or reference is None or reference == 0:
        return None
    return (value - reference) / abs(reference)


def viscosity_sweep(cases: Sequence[tuple[float, Mapping[str, Any]]], reference_viscosity: float
                    ) -> list[SweepRow]:
    """Relative deviation of each quantity in SWEEP_QUANTITIES versus the reference case.

    cases: (viscosity Pa.s, summary dict) pairs, one of which has `reference_viscosity`
    (matched to 1e-9 relative). Returns one row per non-reference case, sorted by viscosity.
    """
    ref = [s for mu, s in cases if math.isclose(mu, reference_viscosity, rel_tol=1e-9)]
    if not ref:
        raise ValueError(f"no case at the reference viscosity {reference_viscosity} Pa.s")
    if reference_viscosity <= 0:
        raise ValueError("viscosity must be positive")
    ref_values = {name: read(ref[0]) for name, read in SWEEP_QUANTITIES.items()}
    rows = []
    for mu, summary in sorted(cases, key=lambda c: c[0]):
        if math.isclose(mu, reference_viscosity, rel_tol=1e-9):
            continue
        ratio = mu / reference_viscosity
        rows.append(SweepRow(
            viscosity_Pa_s=float(mu), relative_change_viscosity=ratio - 1.0,
            deviation={name: relative_deviation(read(summary), ref_values[name])
                       for name, read in SWEEP_QUANTITIES.items()},
            stokes_prediction={name: ratio ** k - 1.0 for name, k in STOKES_EXPONENT.items()}))
    return rows


# ----------------------------------------------------------------------------- pressure-flow curve

@dataclass(frozen=True)
class PressureFlowCurve:
    """Pressure drop versus inflow; flows in mL/min, pressures in cmH2O.

    The fit dp = a Q + b Q^2 (through the origin: no flow, no pressure drop) is the form of a
    viscous resistance plus an inertial loss; for Stokes b is ~0."""

    flow_ml_min: tuple[float, ...]
    dp_cmH2O: tuple[float, ...]
    linear_coeff: float        # a, cmH2O per mL/min
    quadratic_coeff: float     # b, cmH2O per (mL/min)^2
    dp_at_whitaker_cmH2O: float
    whitaker_interpolated: bool  # False: 10 mL/min lies outside the swept range (extrapolated)
    flow_model: str = ""         # the solves' model: "Stokes", "Navier-Stokes", both ("... and ..."), "" unknown

    def predict(self, flow_ml_min: float) -> float:
        return self.linear_coeff * flow_ml_min + self.quadratic_coeff * flow_ml_min ** 2


def fit_pressure_flow(flow_ml_min: Sequence[float], dp_cmH2O: Sequence[float]) -> tuple[float, float]:
    """Least-squares (a, b) of dp = a Q + b Q^2. One flow gives b = 0 (pure resistance)."""
    q = [float(x) for x in flow_ml_min]
    p = [float(x) for x in dp_cmH2O]
    if len(q) != len(p) or not q:
        raise ValueError("need as many pressures as flows, at least one")
    if any(x <= 0 for x in q):
        raise ValueError("flow rates must be positive")
    if len(set(q)) == 1:
        return sum(p) / (len(p) * q[0]), 0.0
    # normal equations of the 2x2 problem [Q Q^2] [a b]^T = p
    s2 = sum(x ** 2 for x in q)
    s3 = sum(x ** 3 for x in q)
    s4 = sum(x ** 4 for x in q)
    t1 = sum(x * y for x, y in zip(q, p))
    t2 = sum(x ** 2 * y for x, y in zip(q, p))
    det = s2 * s4 - s3 * s3
    return (t1 * s4 - t2 * s3) / det, (s2 * t2 - s3 * t1) / det


MODEL_TITLES = {"stokes": "Stokes", "navier-stokes": "Navier-Stokes"}


def model_label(models: Sequence[str | None]) -> str:
    """The flow model of a set of solves, as a report names it: "Stokes", "Navier-Stokes", "Stokes
    and Navier-Stokes" where they are mixed, "" where no solve recorded a known model."""
    known = sorted({MODEL_TITLES[m] for m in (str(x).lower() for x in models) if m in MODEL_TITLES},
                   key=list(MODEL_TITLES.values()).index)
    return " and ".join(known)


def pressure_flow_curve(cases: Sequence[tuple[float, float]]) -> PressureFlowCurve:
    """cases: (inflow mL/min, pressure drop Pa). Sorted by flow; the pressure drop at the
    Whitaker flow (10 mL/min) is the swept value itself when present, else the fit."""
    if not cases:
        raise ValueError("no flow-rate cases")
    ordered = sorted((float(q), float(dp) / CMH2O_PA) for q, dp in cases)
    flows = tuple(q for q, _ in ordered)
    dps = tuple(p for _, p in ordered)
    a, b = fit_pressure_flow(flows, dps)
    exact = [p for q, p in ordered if math.isclose(q, WHITAKER_FLOW_ML_MIN, rel_tol=1e-9)]
    at_whitaker = exact[0] if exact else a * WHITAKER_FLOW_ML_MIN + b * WHITAKER_FLOW_ML_MIN ** 2
    inside = flows[0] <= WHITAKER_FLOW_ML_MIN <= flows[-1]
    return PressureFlowCurve(flows, dps, a, b, at_whitaker, inside)


def whitaker_class(dp_cmH2O: float) -> str:
    """Whitaker's classic reading of the pressure at 10 mL/min: 'unobstructed' (< 15 cmH2O),
    'equivocal' (15-22 cmH2O) or 'obstructed' (> 22 cmH2O)."""
    if dp_cmH2O < WHITAKER_UNOBSTRUCTED_CMH2O:
        return "unobstructed"
    if dp_cmH2O > WHITAKER_OBSTRUCTED_CMH2O:
        return "obstructed"
    return "equivocal"


# ----------------------------------------------------------------------------- mesh convergence

@dataclass(frozen=True)
class GCIResult:
    """Roache's grid convergence index from three meshes, fine (1) to coarse (3).

    Follows Celik et al., J Fluids Eng 130 (2008) 078001: observed order p from the three
    solutions (fixed-point iteration when the refinement ratios differ), Richardson
    extrapolation, GCI = Fs |e_a| / (r^p - 1) with safety factor Fs = 1.25.
    """

    h: tuple[float, float, float]          # representative cell sizes, fine -> coarse
    values: tuple[float, float, float]     # the quantity on each mesh, fine -> coarse
    r21: float
    r32: float
    convergence: str                       # 'monotonic', 'oscillatory' or 'divergent'
    order: float                           # observed order p
    extrapolated: float                    # phi_ext^21
    relative_error_21: float               # e_a^21 = |(phi1 - phi2) / phi1|
    gci_fine: float                        # GCI_fine^21 as a fraction
    gci_medium: float                      # GCI^32 as a fraction
    asymptotic_ratio: float                # GCI^32 / (r21^p GCI^21); ~1 in the asymptotic range


def representative_h_from_cells(n_cells: Sequence[int], dim: int = 3) -> tuple[float, ...]:
    """Representative sizes h_i = N_i^(-1/dim) (the domain volume cancels in the ratios)."""
    if any(n <= 0 for n in n_cells):
        raise ValueError("cell counts must be positive")
    return tuple(float(n) ** (-1.0 / dim) for n in n_cells)


def grid_convergence_index(h: Sequence[float], values: Sequence[float], safety_factor: float = 1.25,
                           max_iterations: int = 200, tol: float = 1e-12) -> GCIResult:
    """GCI of a scalar computed on three meshes. `h` and `values` in any order (paired);
    sorted fine (smallest h) to coarse. Raises ValueError for fewer or more than three meshes,
    equal sizes, or solutions with no change between meshes (the order is undefined)."""
    if len(h) != 3 or len(values) != 3:
        raise ValueError("the grid convergence index needs exactly three meshes")
    pairs = sorted(zip((float(x) for x in h), (float(v) for v in values)))
    (h1, f1), (h2, f2), (h3, f3) = pairs
    if not (0 < h1 < h2 < h3):
        raise ValueError("mesh sizes must be positive and distinct")
    r21, r32 = h2 / h1, h3 / h2
    e21, e32 = f2 - f1, f3 - f2
    if e21 == 0 or e32 == 0:
        raise ValueError("the solution does not change between two meshes: order undefined")
    ratio = e32 / e21
    s = 1.0 if ratio > 0 else -1.0
    if ratio < 0:
        convergence = "oscillatory"
    elif abs(e21) < abs(e32):
        convergence = "monotonic"
    else:
        convergence = "divergent"
    p = abs(math.log(abs(ratio))) / math.log(r21)
    for _ in range(max_iterations):
        q = math.log((r21 ** p - s) / (r32 ** p - s))
        p_new = abs(math.log(abs(ratio)) + q) / math.log(r21)
        if abs(p_new - p) < tol:
            p = p_new
            break
        p = p_new
    extrapolated = (r21 ** p * f1 - f2) / (r21 ** p - 1.0)
    ea21 = abs((f1 - f2) / f1) if f1 != 0 else math.inf
    ea32 = abs((f2 - f3) / f2) if f2 != 0 else math.inf
    gci21 = safety_factor * ea21 / (r21 ** p - 1.0)
    gci32 = safety_factor * ea32 / (r32 ** p - 1.0)
    return GCIResult(h=(h1, h2, h3), values=(f1, f2, f3), r21=r21, r32=r32, convergence=convergence,
                     order=p, extrapolated=extrapolated, relative_error_21=ea21, gci_fine=gci21,
                     gci_medium=gci32, asymptotic_ratio=gci32 / (r21 ** p * gci21))
