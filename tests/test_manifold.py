"""The manifold's kNN cost on point clouds small enough to check by hand (leave-one-episode-out, k_eff, the
normalizer, constant dimensions), against a plain-loop reference on random clouds, and its bytes."""

import io
import math

import numpy as np
import pytest

from pgsim.workers.audit import manifold as manifold_module
from pgsim.workers.audit.manifold import Manifold, ManifoldError, episode_costs

SQUARE = np.array([[0.0, 0.0], [0.0, 1.0], [2.0, 0.0], [2.0, 1.0]])  # episode 0: x = 0; episode 1: x = 2
SQUARE_GROUPS = np.array([0, 0, 1, 1])


def test_square_by_hand():
    """Standardized (x: mean 1, sd 1; y: mean .5, sd .5) the square is (+-1, +-1). A fit corner's neighbours are
    the other episode's two corners only, at 2 and 2*sqrt(2): every LOO distance is 1 + sqrt(2)."""
    fitted = Manifold.fit(SQUARE, SQUARE_GROUPS, k=2)
    np.testing.assert_allclose(fitted.mean, [1.0, 0.5])
    np.testing.assert_allclose(fitted.scale, [1.0, 0.5])
    assert fitted.distance_mean == pytest.approx(1 + math.sqrt(2))
    assert fitted.distance_sd == pytest.approx(0.0, abs=1e-12)
    # (0, .5) standardizes to (-1, 0): 1 from episode 0's corners, sqrt(5) from episode 1's.
    query = np.array([[0.0, 0.5]])
    normalizer = 1 + math.sqrt(2)
    assert fitted.frame_costs(query)[0] == pytest.approx(1 / normalizer)
    assert Manifold.fit(SQUARE, SQUARE_GROUPS, k=3).frame_costs(query)[0] == pytest.approx(
        (2 + math.sqrt(5)) / 3 / normalizer)
    # As a frame of fit episode 0 it may not use its own episode's corners: k_eff = min(3, 2) = 2, both sqrt(5).
    assert Manifold.fit(SQUARE, SQUARE_GROUPS, k=3).frame_costs(query, np.array([0]))[0] == pytest.approx(
        math.sqrt(5) / normalizer)
    # A group that is no fit episode's excludes nothing.
    assert fitted.frame_costs(query, np.array([7]))[0] == pytest.approx(1 / normalizer)
    # k larger than the fit set: k_eff = 4, the mean over all four corners.
    assert Manifold.fit(SQUARE, SQUARE_GROUPS, k=9).frame_costs(query)[0] == pytest.approx(
        (2 + 2 * math.sqrt(5)) / 4 / normalizer)


def test_k_eff_differs_per_fit_point_and_sets_the_normalizer():
    """1-D, episode 0 = {0}, episode 1 = {1, 2, 3}, k = 2. Episode 0's point has three others (nearest 1 and 2:
    mean 1.5); each of episode 1's has only the point 0 (k_eff = 1: distances 1, 2, 3). Raw mean 1.875, and the
    sd of (1.5, 1, 2, 3); standardizing divides every distance by the sd of the data, which cancels in the cost."""
    points = np.array([[0.0], [1.0], [2.0], [3.0]])
    fitted = Manifold.fit(points, np.array([0, 1, 1, 1]), k=2)
    data_sd = math.sqrt(1.25)
    assert fitted.distance_mean == pytest.approx(1.875 / data_sd)
    assert fitted.distance_sd == pytest.approx(np.std([1.5, 1.0, 2.0, 3.0]) / data_sd)
    costs = fitted.frame_costs(np.array([[2.5], [-1.0], [10.0]]))
    np.testing.assert_allclose(costs, [0.5 / 1.875, 1.5 / 1.875, 7.5 / 1.875])
    # The fit points scored as the fit episodes they are give back their own LOO distances over the mean.
    own = fitted.frame_costs(points, np.array([0, 1, 1, 1]))
    np.testing.assert_allclose(own, np.array([1.5, 1.0, 2.0, 3.0]) / 1.875)
    assert own.mean() == pytest.approx(1.0)


def test_a_constant_dimension_is_not_scaled():
    """sd 0 -> scale 1: the constant column neither divides by zero nor changes any distance."""
    flat = np.column_stack([SQUARE, np.full(4, 7.0)])
    fitted = Manifold.fit(flat, SQUARE_GROUPS, k=2)
    np.testing.assert_array_equal(fitted.scale[2], 1.0)
    assert fitted.distance_mean == pytest.approx(1 + math.sqrt(2))
    assert fitted.frame_costs(np.array([[0.0, 0.5, 7.0]]))[0] == pytest.approx(1 / (1 + math.sqrt(2)))
    # off the constant value by 3: (-1, 0, 3) is sqrt(10) from episode 0's corners
    assert fitted.frame_costs(np.array([[0.0, 0.5, 10.0]]))[0] == pytest.approx(
        math.sqrt(10) / (1 + math.sqrt(2)))


def test_coinciding_fit_frames_keep_plain_distances():
    points = np.zeros((4, 3))
    fitted = Manifold.fit(points, SQUARE_GROUPS, k=2)
    assert fitted.distance_mean == 0.0 and fitted.normalizer == 1.0
    np.testing.assert_allclose(fitted.frame_costs(np.array([[3.0, 4.0, 0.0]])), [5.0])


def test_one_episode_is_no_manifold():
    with pytest.raises(ManifoldError, match="1 episode"):
        Manifold.fit(SQUARE, np.zeros(4, dtype=int), k=2)


def reference_costs(fit_points, fit_groups, k, query, query_groups):
    """Plain loops: standardize, then for each query the k_eff nearest allowed fit points."""
    mean, sd = fit_points.mean(axis=0), fit_points.std(axis=0)
    scale = np.where(sd == 0, 1.0, sd)
    fit_std, query_std = (fit_points - mean) / scale, (query - mean) / scale

    def knn(point, group):
        distances = sorted(float(np.sqrt(((point - other) ** 2).sum()))
                           for other, other_group in zip(fit_std, fit_groups) if group is None or other_group != group)
        nearest = distances[:min(k, len(distances))]
        return sum(nearest) / len(nearest)

    normalizer = np.mean([knn(point, group) for point, group in zip(fit_std, fit_groups)])
    return np.array([knn(point, group) for point, group in zip(query_std, query_groups)]) / normalizer


def test_matches_a_plain_loop_reference_in_small_chunks(monkeypatch):
    rng = np.random.default_rng(3)
    fit_points = rng.normal(size=(40, 6)).astype(np.float32)
    fit_groups = np.repeat(np.arange(8), 5)
    query = rng.normal(size=(25, 6)).astype(np.float32) * 2
    query_groups = np.concatenate([np.arange(8), np.full(17, 99)])
    expected = reference_costs(fit_points.astype(np.float64), fit_groups, 5, query.astype(np.float64),
                               [int(g) if g < 8 else None for g in query_groups])
    whole = Manifold.fit(fit_points, fit_groups, k=5).frame_costs(query, query_groups)
    np.testing.assert_allclose(whole, expected, rtol=1e-9)
    monkeypatch.setattr(manifold_module, "CHUNK_ELEMENTS", 7 * 40)  # 7 query rows per block, a ragged last one
    chunked = Manifold.fit(fit_points, fit_groups, k=5).frame_costs(query, query_groups)
    np.testing.assert_allclose(chunked, expected, rtol=1e-9)


def test_bytes_round_trip_exactly_and_repeat():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(30, 5)).astype(np.float32)
    groups = np.repeat(np.arange(6), 5)
    fitted = Manifold.fit(points, groups, k=5)
    data = fitted.to_bytes()
    assert data == Manifold.fit(points, groups, k=5).to_bytes()  # no timestamp in the zip
    loaded = Manifold.from_bytes(data)
    assert loaded.raw_points.dtype == np.float32 and loaded.k == 5
    assert (loaded.distance_mean, loaded.distance_sd) == (fitted.distance_mean, fitted.distance_sd)
    query = rng.normal(size=(9, 5))
    np.testing.assert_array_equal(loaded.frame_costs(query), fitted.frame_costs(query))
    with np.load(io.BytesIO(data), allow_pickle=False) as archive:  # a plain .npz
        assert sorted(archive.files) == sorted(manifold_module._ARRAYS)


def test_episode_costs_are_means_of_their_frames():
    costs, frames = episode_costs(np.array([1.0, 2.0, 4.0, 8.0]), np.array([2, 0, 2, 2]), 4)
    np.testing.assert_array_equal(frames, [1, 0, 3, 0])
    np.testing.assert_allclose(costs[[0, 2]], [2.0, 13 / 3])
    assert np.isnan(costs[[1, 3]]).all()


def test_bad_points_are_refused():
    with pytest.raises(ValueError, match="NaN"):
        Manifold.fit(np.array([[np.nan, 0.0], [1.0, 1.0]]), np.array([0, 1]), k=1)
    fitted = Manifold.fit(SQUARE, SQUARE_GROUPS, k=2)
    with pytest.raises(ValueError, match="3 dimensions"):
        fitted.frame_costs(np.zeros((1, 3)))
