"""Property tests of the pure geometry functions (hypothesis)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fusionmapping import geometry as g

finite = st.floats(-50, 50, allow_nan=False, width=64)


def _rotation(a: float, b: float, c: float) -> np.ndarray:
    """Rotation from three Euler angles (z-y-x), any orientation."""
    Rz = g.rotation_about_z(a)
    cb, sb = np.cos(b), np.sin(b)
    Ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    cc, sc = np.cos(c), np.sin(c)
    Rx = np.array([[1, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return Rz @ Ry @ Rx


angles = st.floats(-np.pi, np.pi, allow_nan=False)
translations = arrays(np.float64, 3, elements=finite)


@st.composite
def rigid(draw):
    return g.make_T(_rotation(draw(angles), draw(angles), draw(angles)), draw(translations))


@st.composite
def intrinsics(draw):
    fx = draw(st.floats(50, 2000))
    fy = fx * draw(st.floats(0.8, 1.25))
    return np.array([[fx, 0, draw(st.floats(10, 700))], [0, fy, draw(st.floats(10, 400))], [0, 0, 1.0]])


@settings(max_examples=60, deadline=None)
@given(intrinsics(), st.integers(2, 12), st.integers(2, 12), st.integers(0, 2**31 - 1))
def test_project_backproject_roundtrip(K, h, w, seed):
    """project(backproject(depth)) gives back each pixel and its depth to 1e-6."""
    depth = np.random.default_rng(seed).uniform(0.1, 120.0, size=(h, w))
    pts = g.backproject(K, depth)
    uv, z, valid = g.project(K, pts.reshape(-1, 3))
    assert valid.all()
    np.testing.assert_allclose(z, depth.ravel(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(uv, g.pixel_grid(h, w).reshape(-1, 2), rtol=0, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(intrinsics(), st.integers(0, 2**31 - 1))
def test_backproject_pixels_matches_dense(K, seed):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.5, 80, size=(5, 7))
    dense = g.backproject(K, depth)
    v, u = 3, 4
    sparse = g.backproject_pixels(K, np.array([[u, v]], float), np.array([depth[v, u]]))
    np.testing.assert_allclose(sparse[0], dense[v, u], atol=1e-9)


@settings(max_examples=80, deadline=None)
@given(rigid(), rigid(), arrays(np.float64, (7, 3), elements=finite))
def test_composition_and_inversion(T_ab, T_bc, p_c):
    """T_ab @ T_bc maps like applying T_bc then T_ab; inverses undo; inv(AB) = inv(B) inv(A)."""
    T_ac = T_ab @ T_bc
    np.testing.assert_allclose(
        g.transform_points(T_ac, p_c), g.transform_points(T_ab, g.transform_points(T_bc, p_c)), atol=1e-9
    )
    np.testing.assert_allclose(g.invert_T(T_ac) @ T_ac, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(g.invert_T(T_ac), g.invert_T(T_bc) @ g.invert_T(T_ab), atol=1e-9)
    np.testing.assert_allclose(g.transform_points(g.invert_T(T_ac), g.transform_points(T_ac, p_c)), p_c, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(st.lists(rigid(), min_size=2, max_size=4))
def test_batched_matches_loop(Ts):
    """Leading batch dimensions give the same answer as a Python loop."""
    T = np.stack(Ts)
    inv = g.invert_T(T)
    for i, Ti in enumerate(Ts):
        np.testing.assert_allclose(inv[i], np.linalg.inv(Ti), atol=1e-8)


def test_project_marks_points_behind_camera_invalid():
    K = np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 1]])
    _, z, valid = g.project(K, np.array([[0, 0, 5.0], [0, 0, -5.0], [1, 1, 0.0]]))
    assert valid.tolist() == [True, False, False]
    assert z[0] == 5.0


def test_transform_keeps_float32_precision_far_from_origin():
    """float64 internally: a point 500 m out moved by 1 mm stays 1 mm apart (float16 would not)."""
    T = g.make_T(np.eye(3), [500.0, 0, 0])
    p = np.array([[0.0, 0, 0], [0.001, 0, 0]], dtype=np.float32)
    out = g.transform_points(T, p)
    assert out.dtype == np.float32
    assert abs((out[1, 0] - out[0, 0]) - 0.001) < 1e-4
