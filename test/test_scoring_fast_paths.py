"""The scoring's fast paths give the floats of the plain formulas they replace.

``metrics.error_quaternion`` multiplies by the inverse with the element formulas of
``quaternion.multiply`` / ``inverse`` written out (no re-validation of its own normalised
arguments) and normalises with ``np.linalg.norm``'s sum of squares written out: bit for bit
the same. ``metrics.nees_sums`` solves ``S x = e`` by its Cholesky factor
instead of ``np.linalg.solve`` per matrix: the same NEES to rounding (both exact to
about the condition number times the machine epsilon).
"""

import numpy as np
import pytest

from estimator import metrics, quaternion as qm


def _quats(rng, n):
    q = rng.normal(size=(n, 4)) * rng.choice([1e-3, 1.0, 1e3], size=(n, 1))
    q[::5, 1] = 0.0
    q[::7, 2] = -0.0
    q[::11, :3] = 0.0
    return q


def test_error_quaternion_is_the_product_with_the_inverse_bit_for_bit():
    rng = np.random.default_rng(5)
    for n in (1, 3, 1000):
        a, b = _quats(rng, n), _quats(rng, n)
        want = qm.multiply(qm.normalize(a), qm.inverse(qm.normalize(b)))
        assert metrics.error_quaternion(a, b).tobytes() == want.tobytes()
        e = metrics.error_quaternion(a, b)
        np.testing.assert_array_equal(metrics.rotation_vector_world(e),
                                      metrics.rotation_error_world(a, b))
        got = metrics.error_angles(e)
        want = metrics.angle_errors(a, b)
        for name in ('total', 'heading', 'inclination'):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))


def test_nees_by_the_cholesky_factor_equals_the_solver():
    rng = np.random.default_rng(7)
    n = 2000
    a = rng.normal(size=(n, 3, 3))
    scale = 10.0 ** rng.uniform(-4, 0, size=(n, 3))  # condition numbers up to ~1e8
    s = np.einsum('nij,nkj->nik', a * scale[:, None, :], a * scale[:, None, :])
    e = rng.normal(size=(n, 3)) * 1e-3
    for d, ix in ((3, slice(0, 3)), (2, slice(0, 2)), (1, slice(2, 3))):
        sd, ed = s[:, ix, ix], e[:, ix]
        want = np.einsum('ni,ni->n', ed, np.linalg.solve(sd, ed[:, :, None])[:, :, 0])
        got = metrics._quadratic_form_inverse(sd, ed)
        cond = np.linalg.cond(sd)
        # both are exact to about cond * eps (relative)
        for bound, rtol in ((1e4, 1e-10), (1e8, 1e-7)):
            good = cond < bound
            assert np.count_nonzero(good) > 100
            np.testing.assert_allclose(got[good], want[good], rtol=rtol)


def test_a_factor_that_breaks_down_is_solved_by_the_solver():
    # positive definite by eigvalsh (smallest eigenvalue ~3e-18), but the second pivot of the
    # Cholesky factor rounds to zero
    a, b, c = 0.9677471780157282, -0.1533471020548487, 0.02429904653076447
    s = np.array([[[a, b], [b, c]], [[2.0, 0.5], [0.5, 1.0]]])
    assert np.all(np.linalg.eigvalsh(s)[:, 0] > 0.0)
    assert c - (b / np.sqrt(a)) ** 2 <= 0.0
    e = np.array([[1e-3, 2e-3], [1e-3, 2e-3]])
    want = np.einsum('ni,ni->n', e, np.linalg.solve(s, e[:, :, None])[:, :, 0])
    got = metrics._quadratic_form_inverse(s, e)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_the_scores_normalisation_is_the_quaternion_modules():
    rng = np.random.default_rng(11)
    q = _quats(rng, 5000)
    assert metrics._quats(q, 'q').tobytes() == qm.normalize(q).tobytes()
    for bad in ([np.nan, 0.0, 0.0, 1.0], [np.inf, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]):
        with pytest.raises(ValueError) as got:
            metrics._quats(np.array([bad, [0.0, 0.0, 0.0, 1.0]]), 'q')
        with pytest.raises(ValueError) as want:
            qm.normalize(np.array([bad, [0.0, 0.0, 0.0, 1.0]]))
        assert str(got.value) == str(want.value)
    huge = np.array([[1e200, 0.0, 0.0, 1e200]])
    with np.errstate(over='ignore'):  # both overflow the same way
        np.testing.assert_array_equal(metrics._quats(huge, 'q'), qm.normalize(huge))
