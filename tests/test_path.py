"""Toolpaths: NURBS evaluation, arc-length parametrization, and the curvature-limited feed profile."""

import json

import numpy as np
import pytest

from workbench.feedrate import curvature_limited
from workbench.feedrate.profile import FeedSettingsError
from workbench.path.nurbs import ArcLengthPath, PathFileError, butterfly, load_nurbs


@pytest.fixture(scope="module")
def bfly():
    return butterfly()


def quarter_circle(tmp_path, r=7.0):
    """Exact rational quadratic quarter circle: known length pi r / 2 and curvature 1 / r."""
    d = {"degree": 2, "control_points": [[r, 0], [r, r], [0, r]], "weights": [1, np.sqrt(0.5), 1], "knots": [0, 0, 0, 1, 1, 1]}
    p = tmp_path / "arc.json"
    p.write_text(json.dumps(d))
    return ArcLengthPath.from_nurbs(load_nurbs(p)), r


def test_circle_known_truth(tmp_path):
    path, r = quarter_circle(tmp_path)
    assert path.length_mm == pytest.approx(np.pi * r / 2, rel=1e-10)
    p = np.linspace(0, 1, 1001)
    xy = path.f(p)
    np.testing.assert_allclose(np.hypot(xy[:, 0], xy[:, 1]), r, rtol=1e-12)
    np.testing.assert_allclose(np.arctan2(xy[:, 1], xy[:, 0]), p * np.pi / 2, atol=1e-7)  # arc length is angle * r
    np.testing.assert_allclose(path.curvature(p), 1 / r, rtol=1e-9)
    np.testing.assert_allclose(path.theta(p), p * np.pi / 2 + np.pi / 2, atol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(path.df(p), axis=1), path.length_mm, rtol=1e-12)


def test_butterfly_length_and_uniform_speed(bfly):
    assert bfly.length_mm == pytest.approx(382.8596, abs=1e-3)  # DESIGN.md: about 383 mm
    p = np.linspace(0, 1, 200001)
    xy = bfly.f(p)
    chords = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert chords.sum() == pytest.approx(bfly.length_mm, rel=1e-7)
    # p is arc length: equal steps of p are equal arcs; chords fall short only where the arc bends,
    # by (c/R)^2/24 = 2.8e-4 at the 0.023 mm cusps
    np.testing.assert_allclose(chords, bfly.length_mm / 200000, rtol=3.5e-4)
    # df/dp agrees with finite differences of f
    mid = (xy[2:] - xy[:-2]) / (2 * (p[1] - p[0]))
    i = np.arange(1, p.size - 1, 997)
    np.testing.assert_allclose(bfly.df(p[i]), mid[i - 1], rtol=0, atol=1e-3 * bfly.length_mm)
    assert 1 / bfly.curvature(p).max() == pytest.approx(0.0231, abs=5e-4)  # the cusps: radius ~0.02 mm
    np.testing.assert_allclose(xy[0], xy[-1], atol=1.1e-3)  # closed (to the file's 1 um)


def test_bad_path_files(tmp_path):
    (tmp_path / "a.json").write_text("{}")
    with pytest.raises(PathFileError, match=r"a.json: not a NURBS file \(KeyError"):
        load_nurbs(tmp_path / "a.json")
    d = {"degree": 3, "control_points": [[0, 0], [1, 1]], "weights": [1, 1], "knots": [0, 1]}
    (tmp_path / "b.json").write_text(json.dumps(d))
    with pytest.raises(PathFileError, match=r"knots: expected 6 non-decreasing numbers, found 2"):
        load_nurbs(tmp_path / "b.json")


def test_curvature_limited_profile_respects_its_limits(bfly):
    v, a = 15.0, 500.0
    prof = curvature_limited(bfly, ts=0.002, v_max_mm_s=v, a_max_mm_s2=a)
    assert prof.p[0] == 0 and prof.p[-1] == 1 and np.all(np.diff(prof.p) >= 0)
    s = prof.p * bfly.length_mm
    speed = np.diff(s) / 0.002
    assert speed.max() <= v * (1 + 1e-6)
    accel_t = np.diff(speed) / 0.002
    assert np.percentile(np.abs(accel_t), 99.9) <= a * 1.05  # tangential
    mid = 0.5 * (prof.p[1:] + prof.p[:-1])
    assert np.max(speed**2 * bfly.curvature(mid)) <= a * 1.05  # centripetal
    assert speed[:50].max() == 0 and speed[-50:].max() == 0  # dwell at rest at both ends
    assert 20 < prof.duration_s < 40
    with pytest.raises(FeedSettingsError, match="v_max_mm_s: expected a positive number, found -1"):
        curvature_limited(bfly, ts=0.002, v_max_mm_s=-1, a_max_mm_s2=a)


def test_kept_path_gives_the_paths_values_to_the_bit(bfly):
    """The closed loop's kept evaluations (workbench.path.kept): the same values as the path's own
    (to the bit) whether a position is new, evaluated before, repeated within one array, or in an
    array too long to keep; the store starts again when full."""
    from workbench.path.kept import KeptPath

    kept = KeptPath(bfly, max_size=64, max_points=200)
    rng = np.random.default_rng(3)
    seen = np.sort(rng.uniform(0, 1, 40))
    for p in (seen, seen[::-1], np.concatenate([seen[:10], rng.uniform(0, 1, 20), seen[:3], [1.0, 1.0, 0.0]]), np.full(5, seen[7])):
        x, d = kept.f_df(p)
        x0, d0 = bfly.f_df(p)
        assert np.array_equal(x, x0) and np.array_equal(d, d0)
        assert np.array_equal(kept.f(p), bfly.f(p)) and np.array_equal(kept.df(p), bfly.df(p))
        assert x.flags.c_contiguous and d.flags.c_contiguous and x.shape == (p.size, 2)
    grid = np.linspace(0, 1, 65)  # longer than max_size: evaluated, not kept
    n_kept = len(kept._index)
    assert np.array_equal(kept.df(grid), bfly.df(grid)) and len(kept._index) == n_kept
    last = seen
    for _ in range(8):  # past max_points: starts again, still the same values (arrays of old and new points too)
        p = np.concatenate([last[:20], rng.uniform(0, 1, 40)])
        assert np.array_equal(kept.f(p), bfly.f(p))
        last = p
    assert len(kept._index) <= 200
    assert kept.length_mm == bfly.length_mm and np.array_equal(kept.curvature(seen), bfly.curvature(seen))  # the rest: the path's own
    assert np.array_equal(kept.f(seen.astype(np.float32)), bfly.f(seen.astype(np.float32)))  # not float64: the path's own
    assert np.array_equal(kept.df(np.array([-0.0, 0.0])), bfly.df(np.array([-0.0, 0.0])))  # zero's sign kept apart


def test_kept_path_copies_and_pickles(bfly):
    import copy
    import pickle

    from workbench.path.kept import KeptPath

    kept = KeptPath(bfly, max_size=64)
    p = np.linspace(0.2, 0.3, 50)
    want = kept.f(p)
    for other in (copy.copy(kept), copy.deepcopy(kept), pickle.loads(pickle.dumps(kept))):
        assert np.array_equal(other.f(p), want) and other.length_mm == bfly.length_mm
