import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unilact.data import depth


def test_clip_maps_near_far_to_unit_interval():
    d = np.array([[[0.1, 0.2, 1.6, 3.0, 9.0]]], np.float32)
    out = depth.normalise(d, "clip", near=0.2, far=3.0)
    np.testing.assert_allclose(out[0, 0], [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-4)


def test_minmax_is_per_frame_and_ignores_invalid():
    d = np.array([[[1.0, 2.0, 3.0, 0.0]], [[10.0, 20.0, np.nan, 30.0]]], np.float32)
    out = depth.normalise(d, "minmax", near=0.2, far=3.0, invalid_fill=0.0)
    np.testing.assert_allclose(out[0, 0], [0.0, 0.5, 1.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(out[1, 0], [0.0, 0.5, 0.0, 1.0], atol=1e-4)


def test_invalid_is_explicit_in_the_code():
    d = np.array([[[0.0, np.nan, np.inf, -1.0, 1.0]]], np.float32)
    code = depth.encode(d, "clip", 0.2, 3.0)
    assert code.dtype == np.uint16
    assert (code[0, 0, :4] == 0).all() and code[0, 0, 4] > 0
    assert depth.decode(code, invalid_fill=1.0)[0, 0, 0] == 1.0
    assert depth.decode(code, invalid_fill=0.0)[0, 0, 0] == 0.0


def test_all_invalid_frame_and_constant_frame():
    d = np.zeros((2, 3, 3), np.float32)
    d[1] = 2.0
    code = depth.encode(d, "minmax", 0.2, 3.0)
    assert (code[0] == 0).all()
    assert (depth.decode(code[1:]) == 0.0).all()  # constant valid frame -> 0, not NaN


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.2, 3.0), min_size=1, max_size=20))
def test_clip_round_trip_precision(values):
    d = np.array(values, np.float32)[None, None]
    got = depth.normalise(d, "clip", 0.2, 3.0)
    want = (d - 0.2) / 2.8
    assert np.abs(got - want).max() <= 1.0 / 65534 + 1e-6


def test_unknown_mode():
    with pytest.raises(ValueError, match="not one of"):
        depth.encode(np.ones((1, 2, 2), np.float32), "log", 0.2, 3.0)
