import math

import pytest

from cfd.sweeps import (CMH2O_PA, fit_pressure_flow, grid_convergence_index, inflow_ml_min,
                        outlet_mean_velocity_m_s, pressure_flow_curve, relative_deviation,
                        representative_h_from_cells, viscosity_sweep, whitaker_class)


def _summary(mu: float, dp_per_mu: float = 5000.0, vmax: float = 0.02, wss_per_mu: float = 50.0):
    """A Stokes-like summary: pressure and WSS proportional to mu, velocity independent of it."""
    return {"pressure_drop_Pa": dp_per_mu * mu, "velocity_max_m_s": vmax,
            "wss_mean_Pa": wss_per_mu * mu, "wss_p99_Pa": 4 * wss_per_mu * mu,
            "faces": {"wall": {"role": "wall", "flow_mL_min": 0.0},
                      "in_a": {"role": "inlet", "flow_mL_min": -0.75, "area_mm2": 4.0},
                      "in_b": {"role": "inlet", "flow_mL_min": -0.25, "area_mm2": 2.0},
                      "ureter": {"role": "outlet", "flow_mL_min": 1.0, "area_mm2": 3.0}}}


def test_relative_deviation_by_hand():
    assert relative_deviation(1.1, 1.0) == pytest.approx(0.1, rel=1e-12)
    assert relative_deviation(-0.9, -1.0) == pytest.approx(0.1, rel=1e-12)  # relative to |ref|
    assert relative_deviation(1.0, 0.0) is None
    assert relative_deviation(None, 1.0) is None


def test_outlet_mean_velocity_and_inflow():
    s = _summary(0.002)
    # 1 mL/min = 1e-6/60 m^3/s through 3 mm^2 = 3e-6 m^2 -> 5.5556e-3 m/s
    assert outlet_mean_velocity_m_s(s) == pytest.approx(1e-6 / 60 / 3e-6, rel=1e-12)
    assert inflow_ml_min(s) == pytest.approx(1.0, rel=1e-12)
    del s["faces"]["ureter"]["area_mm2"]
    assert outlet_mean_velocity_m_s(s) is None
    assert outlet_mean_velocity_m_s(s, {"ureter": 6.0}) == pytest.approx(1e-6 / 60 / 6e-6, rel=1e-12)


def test_viscosity_sweep_stokes_scaling():
    ref = 0.002
    cases = [(mu, _summary(mu)) for mu in (0.0018, 0.002, 0.0022)]
    rows = viscosity_sweep(cases, ref)
    assert [r.viscosity_Pa_s for r in rows] == [0.0018, 0.0022]
    low, high = rows
    # pressure and WSS proportional to mu: exactly -10 % and +10 % (1e-12 relative)
    for name in ("pressure drop", "mean WSS", "99th-percentile WSS"):
        assert low.deviation[name] == pytest.approx(-0.1, abs=1e-12)
        assert high.deviation[name] == pytest.approx(0.1, abs=1e-12)
        assert high.stokes_prediction[name] == pytest.approx(0.1, abs=1e-12)
    for name in ("mean velocity", "max velocity"):
        assert low.deviation[name] == pytest.approx(0.0, abs=1e-15)
        assert low.stokes_prediction[name] == 0.0
    assert high.relative_change_viscosity == pytest.approx(0.1, rel=1e-9)


def test_viscosity_sweep_needs_reference():
    with pytest.raises(ValueError, match="reference viscosity"):
        viscosity_sweep([(0.0018, _summary(0.0018))], 0.002)


def test_pressure_flow_fit_by_hand():
    # dp = 2 Q + 0.1 Q^2 exactly at three flows -> the fit recovers a and b
    flows = [1.0, 5.0, 10.0]
    dps = [2 * q + 0.1 * q * q for q in flows]
    a, b = fit_pressure_flow(flows, dps)
    assert a == pytest.approx(2.0, rel=1e-10)
    assert b == pytest.approx(0.1, rel=1e-10)
    # one flow: pure resistance
    assert fit_pressure_flow([4.0], [8.0]) == (2.0, 0.0)


def test_pressure_flow_curve_whitaker_value():
    # Stokes: dp linear in Q; 1.5 cmH2O per mL/min -> 15 cmH2O at 10 mL/min (extrapolated from 1, 5)
    curve = pressure_flow_curve([(5.0, 7.5 * CMH2O_PA), (1.0, 1.5 * CMH2O_PA)])
    assert curve.flow_ml_min == (1.0, 5.0)
    assert curve.dp_cmH2O[0] == pytest.approx(1.5, rel=1e-12)
    assert curve.dp_at_whitaker_cmH2O == pytest.approx(15.0, rel=1e-10)
    assert not curve.whitaker_interpolated
    # with 10 mL/min swept, the value at 10 is the computed one, not the fit
    curve = pressure_flow_curve([(1.0, 1.0 * CMH2O_PA), (5.0, 5.5 * CMH2O_PA), (10.0, 25.0 * CMH2O_PA)])
    assert curve.dp_at_whitaker_cmH2O == pytest.approx(25.0, rel=1e-12)
    assert curve.whitaker_interpolated


@pytest.mark.parametrize("dp, label", [(14.99, "unobstructed"), (15.0, "equivocal"), (22.0, "equivocal"),
                                       (22.01, "obstructed")])
def test_whitaker_bands(dp, label):
    assert whitaker_class(dp) == label


def test_gci_constant_ratio_by_hand():
    # phi = 1 + h^2 on h = 1, 2, 4: e21 = 3, e32 = 12, p = log2(12/3) = 2, phi_ext = (4*2-5)/3 = 1,
    # e_a = |2-5|/2 = 1.5, GCI_fine = 1.25 * 1.5 / (2^2 - 1) = 0.625
    g = grid_convergence_index([4.0, 1.0, 2.0], [17.0, 2.0, 5.0])
    assert g.order == pytest.approx(2.0, rel=1e-12)
    assert g.extrapolated == pytest.approx(1.0, rel=1e-12)
    assert g.relative_error_21 == pytest.approx(1.5, rel=1e-12)
    assert g.gci_fine == pytest.approx(0.625, rel=1e-12)
    assert g.convergence == "monotonic"


def test_gci_celik_2008_worked_example():
    # Celik et al., J Fluids Eng 130 (2008) 078001, Table 1, first column (2-D, N = 18000/8000/4500):
    # r21 = 1.5, r32 = 1.333, p = 1.53, phi_ext = 6.1685, e_a21 = 1.5 %, GCI_fine21 = 2.17 %
    h = representative_h_from_cells([18000, 8000, 4500], dim=2)
    g = grid_convergence_index(h, [6.063, 5.972, 5.863])
    assert g.r21 == pytest.approx(1.5, rel=1e-12)
    assert g.r32 == pytest.approx(4 / 3, rel=1e-12)
    assert g.order == pytest.approx(1.53, abs=0.005)
    assert g.extrapolated == pytest.approx(6.1685, abs=5e-4)
    assert g.relative_error_21 == pytest.approx(0.015, abs=5e-4)
    assert g.gci_fine == pytest.approx(0.0217, abs=5e-4)


def test_gci_oscillatory_and_errors():
    g = grid_convergence_index([1, 2, 4], [1.0, 1.1, 0.9])
    assert g.convergence == "oscillatory"
    assert math.isfinite(g.order)
    with pytest.raises(ValueError, match="three meshes"):
        grid_convergence_index([1, 2], [1.0, 2.0])
    with pytest.raises(ValueError, match="distinct"):
        grid_convergence_index([1, 1, 2], [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="does not change"):
        grid_convergence_index([1, 2, 4], [1.0, 1.0, 2.0])


def test_the_model_label_names_each_model_once_and_a_mix():
    from cfd.sweeps import model_label

    assert model_label(["stokes", "stokes"]) == "Stokes"
    assert model_label(["navier-stokes"]) == "Navier-Stokes"
    assert model_label(["navier-stokes", "stokes", None]) == "Stokes and Navier-Stokes"
    assert model_label([None, "k-epsilon"]) == ""
