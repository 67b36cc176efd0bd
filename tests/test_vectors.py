"""The short-vector arithmetic the stages use in place of NumPy's: the same bits, whatever the shapes."""

import numpy as np
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from prepare.geometry.vectors import cross, lengths

FLOATS = st.sampled_from([np.float32, np.float64])


def vectors(size: int, dtype, shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=6)):
    return shape.flatmap(lambda s: hnp.arrays(dtype, s + (size,), elements=st.floats(-1e6, 1e6, width=32)))


@settings(max_examples=300, deadline=None)
@given(st.data(), FLOATS, st.sampled_from([2, 3, 4]))
def test_lengths_are_numpys_norm_to_the_bit(data, dtype, size):
    v = data.draw(vectors(size, dtype))
    found, expected = lengths(v), np.linalg.norm(v, axis=-1)
    assert found.shape == expected.shape and found.dtype == expected.dtype and np.array_equal(found, expected)


@settings(max_examples=300, deadline=None)
@given(st.data(), FLOATS, FLOATS)
def test_cross_products_are_numpys_to_the_bit_broadcast(data, first, second):
    a = data.draw(vectors(3, first))
    b = data.draw(vectors(3, second, hnp.broadcastable_shapes(a.shape[:-1], max_dims=3, max_side=6)))
    found, expected = cross(a, b), np.cross(a, b)
    assert found.shape == expected.shape and found.dtype == expected.dtype and np.array_equal(found, expected)
    assert np.array_equal(cross(a, [1.0, 0.0, 0.0]), np.cross(a, [1.0, 0.0, 0.0]))  # a list, as the callers give
