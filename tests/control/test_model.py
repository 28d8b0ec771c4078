"""Model structure, regressor timing, realization, internal model and gain structure validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from arsc_rt.control import (
    ClosedLoop,
    DimensionError,
    GainStructure,
    GainStructureError,
    InternalModel,
    InvalidParameterError,
    ModelStructure,
    Regressor,
    realize,
    split_theta,
    theta_from_matrices,
)


def test_structure_properties() -> None:
    s = ModelStructure(n_outputs=2, n_inputs=1, n=2, m=0, d=1)
    assert (s.d_total, s.N, s.n_params, s.n_regulated) == (2, 2, 5, 1)
    assert s.param_names(0) == ("-A1[0,0]", "-A1[0,1]", "-A2[0,0]", "-A2[0,1]", "B0[0,0]")
    s2 = ModelStructure(2, 2, n=2, m=1, d=2, regulated=(1, 0))
    assert (s2.d_total, s2.N, s2.n_params) == (3, 4, 8)
    assert s2.param_names(1)[-1] == "B1[1,1]"
    np.testing.assert_array_equal(s2.regulation_matrix(), [[0, 1], [1, 0]])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_outputs": 0, "n_inputs": 1, "n": 1}, "n_outputs must be >= 1"),
        ({"n_outputs": 1, "n_inputs": 1, "n": 1, "d": 0}, "d must be >= 1"),
        ({"n_outputs": 1, "n_inputs": 1, "n": 1, "m": 1.5}, "m must be an integer"),
        ({"n_outputs": 2, "n_inputs": 1, "n": 1, "regulated": (2,)}, "expected 0 <= index < α=2"),
        ({"n_outputs": 2, "n_inputs": 1, "n": 1, "regulated": (1, 1)}, "repeated"),
        ({"n_outputs": 2, "n_inputs": 1, "n": 1, "regulated": ()}, "expected at least 1"),
    ],
)
def test_structure_validation(kwargs, match) -> None:
    with pytest.raises((InvalidParameterError, DimensionError), match=match):
        ModelStructure(**kwargs)


def test_regressor_entries_are_the_documented_samples() -> None:
    s = ModelStructure(n_outputs=1, n_inputs=1, n=2, m=1, d=2)
    reg = Regressor(s)
    for t in range(6):
        assert reg.ready == (t >= 3)
        reg.push([10.0 + t], [100.0 + t])
    # After pushes of ticks 0..5, φ predicts tick 6: [y5, y4, ua(6-2)=ua4, ua3].
    np.testing.assert_array_equal(reg.phi(), [15.0, 14.0, 104.0, 103.0])
    snap = reg.state()
    reg.push([0.0], [0.0])
    reg.set_state(snap)
    np.testing.assert_array_equal(reg.phi(), [15.0, 14.0, 104.0, 103.0])
    with pytest.raises(DimensionError, match="u_applied has 2 entries; expected β=1"):
        reg.push([1.0], [1.0, 2.0])


def test_realization_general_delay_and_round_trip() -> None:
    s = ModelStructure(n_outputs=1, n_inputs=1, n=1, m=1, d=2)  # d_total=3, N=4
    theta = np.array([[0.5, 2.0, 3.0]])  # y = 0.5 y(t-1) + 2 ua(t-2) + 3 ua(t-3)
    Phi, Gamma, Cm = realize(s, theta)
    assert Phi.shape == (4, 4)
    np.testing.assert_array_equal(Gamma.ravel(), [3.0, 2.0, 0.0, 0.0])
    np.testing.assert_array_equal(Phi[:, -1], [0, 0, 0, 0.5])
    # Impulse response of the realization equals the ARMA model with u(t) = ua(t+1).
    x = np.zeros(4)
    ys = []
    for t in range(8):
        ys.append(float((Cm @ x)[0]))
        x = Phi @ x + Gamma[:, 0] * (1.0 if t == 0 else 0.0)
    expected = [0, 0, 0, 2.0, 3.0 + 0.5 * 2.0, 0.5 * (3.0 + 1.0), 0.25 * 4.0, 0.125 * 4.0]
    np.testing.assert_allclose(ys, expected)
    A, B = split_theta(s, theta)
    np.testing.assert_array_equal(theta_from_matrices(s, A, B), theta)
    with pytest.raises(DimensionError, match="theta has 4 columns; expected n_params=3"):
        realize(s, np.zeros((1, 4)))


def test_internal_models() -> None:
    c = InternalModel.constant()
    assert c.compensator(1)[0].tolist() == [[1.0]] and c.compensator(1)[1].tolist() == [[1.0]]
    w = 0.3
    sinus = InternalModel.sinusoid(w)
    Cs, Bs = sinus.compensator(2)
    np.testing.assert_allclose(Cs[:2, :2], [[0, 1], [-1, 2 * math.cos(w)]])
    np.testing.assert_array_equal(Bs, [[1, 0], [1, 0], [0, 1], [0, 1]])
    np.testing.assert_allclose(np.sort(np.angle(sinus.modes())), [-w, w])
    # Constant plus sinusoid: b = ones would be uncontrollable, the default e_p is not.
    combo = InternalModel.from_modes([1.0, np.exp(1j * w), np.exp(-1j * w)])
    assert combo.order == 3 and combo.input_vector == (0.0, 0.0, 1.0)
    with pytest.raises(InvalidParameterError, match="not controllable"):
        InternalModel.from_modes([1.0, np.exp(1j * w), np.exp(-1j * w)], input_vector=[1, 1, 1])
    with pytest.raises(InvalidParameterError, match="monic"):
        InternalModel.from_polynomial([2.0, 1.0])
    with pytest.raises(InvalidParameterError):
        InternalModel.sinusoid(0.0)


def test_gain_structure_validation_messages() -> None:
    s = ModelStructure(n_outputs=2, n_inputs=1, n=2)
    im = InternalModel.constant()
    with pytest.raises(DimensionError, match="G1 has 3 columns; expected α=2"):
        GainStructure(G0=[["a"]], G1=[["b", 0.0, 1.0]], G2=[[1.0]], Ky=[["c", "d"]], Ke=[[1.0]], Kn=[["k"]])
    gs = GainStructure(G0=[["a"]], G1=[["b", 0.0, 1.0]], G2=[[1.0]], Ky=[["c", "d", "e"]], Ke=[[1.0]], Kn=[["k"]])
    with pytest.raises(DimensionError, match="Ky has 3 columns; expected α=2"):
        gs.validate(s, im)
    with pytest.raises(GainStructureError, match="appears twice"):
        GainStructure(G0=[["a"]], G1=[["a", 0.0]], G2=[[1.0]], Ky=[["c", "d"]], Ke=[[1.0]], Kn=[["k"]])
    with pytest.raises(GainStructureError, match="finite"):
        GainStructure(G0=[[math.nan]], G1=[[0.0, 0.0]], G2=[[1.0]], Ky=[["c", "d"]], Ke=[[1.0]], Kn=[["k"]])
    with pytest.raises(DimensionError, match="Kn has 2 columns; expected p·r=1"):
        ClosedLoop(s, im, GainStructure(G0=[], G1=[], G2=[], Ky=[["c", "d"]], Ke=[], Kn=[["k", "j"]]))


def test_gain_structure_with_no_stabilizing_compensator() -> None:
    s = ModelStructure(n_outputs=1, n_inputs=1, n=1)
    gs = GainStructure(G0=[], G1=[], G2=[], Ky="ky", Ke=[], Kn="kn")
    assert gs.s == 0 and gs.free_names == ("ky", "kn")
    cl = ClosedLoop(s, InternalModel.constant(), gs)
    assert cl.M == 3
    mats = gs.matrices([2.0, 3.0])
    assert mats["Ke"].shape == (1, 0) and mats["G1"].shape == (0, 1)
    A = cl.assemble_theta([[0.5, 1.0]], [2.0, 3.0])
    assert A.shape == (3, 3)
