"""How tests compare numbers computed by different programs or on different machines (docs/development.md)."""

import numpy as np

# float32 results of one computation done by two programs (or one program compiled for two CPUs) differ by a few
# units in the last place per operation; through the tiny models' few layers that stays well under 1e-5.
FLOAT32_ATOL = 1e-5


def assert_same_neighbours(got, expected, rtol: float = 1e-5):
    """Two searches' `(distances, indices)` agree up to ties: rank by rank the distances agree within `rtol` (of the
    largest), and the neighbours differ only among those whose distance ties with the last one listed (an equal
    candidate just outside the list may take its place). Candidates tied inside the list may trade ranks."""
    (got_d, got_i), (expected_d, expected_i) = got, expected
    got_d, expected_d = np.asarray(got_d, np.float64), np.asarray(expected_d, np.float64)
    assert got_i.shape == expected_i.shape == got_d.shape == expected_d.shape, (got_i.shape, expected_i.shape)
    tolerance = rtol * np.abs(expected_d).max(initial=0.0)
    np.testing.assert_allclose(got_d, expected_d, rtol=0, atol=tolerance, err_msg="the distances differ by rank")
    for row in np.flatnonzero((np.asarray(got_i) != np.asarray(expected_i)).any(axis=1)):
        listed = [dict(zip(got_i[row].tolist(), got_d[row])), dict(zip(expected_i[row].tolist(), expected_d[row]))]
        for index in set(listed[0]) & set(listed[1]):
            assert abs(listed[0][index] - listed[1][index]) <= tolerance, (row, index, "listed at other distances")
        for index, distance in {**{i: listed[0][i] for i in set(listed[0]) - set(listed[1])},
                                **{i: listed[1][i] for i in set(listed[1]) - set(listed[0])}}.items():
            assert abs(distance - expected_d[row, -1]) <= tolerance, (row, index, "listed by one search only")
