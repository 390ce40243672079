"""The manifold of successful nominal frames and a frame's distance to it (paper Sec. III, "The visual audit,
defined precisely"): pure numpy, no encoder, no store.

The fit points are the embeddings of the frames of successful nominal episodes, standardized per dimension with
the fit set's own mean and sd. A frame's cost is its mean Euclidean distance, in that space, to its k nearest fit
points, divided by the same statistic of the fit points themselves (its mean over the fit set), so a cost of 1 is
"as far from the manifold as a typical successful frame is from the others".

Consecutive frames of one episode are near-copies, so a fit frame's own distance must not count its siblings: the
neighbours of a fit frame exclude every frame of its own episode (leave-one-EPISODE-out), both when the normalizer
is measured and when a fit episode is scored. k_eff = min(k, the points left to choose from).

Distances are float64 from one matrix product per chunk of query rows (|y|^2 + |x|^2 - 2 y.x, clamped at 0): the
chunk size depends only on the number of fit points, so the same inputs give the same bits, and memory stays at
about CHUNK_ELEMENTS doubles whatever the number of queries.
"""

from __future__ import annotations

import functools
import io
import zipfile
from dataclasses import dataclass

import numpy as np

from pgsim.errors import CellError

CHUNK_ELEMENTS = 1 << 22  # query rows x fit points per distance block: 32 MiB of float64
_ARRAYS = ("raw_points", "mean", "scale", "groups", "k", "distance_mean", "distance_sd")
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # np.savez stamps the wall clock into the zip: the same manifold, other bytes


class ManifoldError(CellError, ValueError):
    """A fit set no manifold can be measured on (fewer than two episodes: no leave-one-episode-out neighbour)."""


@dataclass(frozen=True, eq=False)
class Manifold:
    """The fit set standardized, and its own leave-one-episode-out kNN distance statistics.

    raw_points (N, D) as given (float32 embeddings stay float32 in `to_bytes`); points (N, D) float64 standardized;
    groups (N,) int64 episode ids; mean, scale (D,) float64 (scale is the sd, 1 where a dimension is constant).
    """

    raw_points: np.ndarray
    mean: np.ndarray
    scale: np.ndarray
    points: np.ndarray
    groups: np.ndarray
    k: int
    distance_mean: float
    distance_sd: float

    @functools.cached_property
    def point_norms(self) -> np.ndarray:
        """(N,) squared norms of the standardized fit points: kept, since a training reward scores a few frames at
        a time and would otherwise recompute them every call."""
        return squared_norms(self.points)

    @classmethod
    def fit(cls, points: np.ndarray, groups: np.ndarray, k: int) -> Manifold:
        """Fit on `points` (N, D) whose rows belong to episodes `groups` (N,) ints; at least two episodes."""
        raw, groups = _as_points(points), np.asarray(groups, dtype=np.int64)
        if groups.shape != (raw.shape[0],):
            raise ValueError(f"groups has shape {groups.shape}; expected ({raw.shape[0]},), one per point")
        if k < 1:
            raise ValueError(f"k must be at least 1, got {k}")
        if len(np.unique(groups)) < 2:
            raise ManifoldError(f"the fit set has {len(np.unique(groups))} episode(s); leave-one-episode-out "
                                "needs at least two")
        mean, scale = standardization(raw)
        standardized = (raw.astype(np.float64) - mean) / scale
        own = knn_mean_distances(standardized, standardized, k, groups, groups)
        distance_mean = float(own.mean())
        return cls(raw, mean, scale, standardized, groups, int(k), distance_mean, float(own.std()))

    @property
    def normalizer(self) -> float:
        """What a distance is divided by: the fit set's mean LOO distance (1 when the fit frames all coincide, so
        there is no spread to measure against and costs stay plain distances)."""
        return self.distance_mean if self.distance_mean > 0 else 1.0

    def frame_costs(self, points: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
        """(M,) float64: each row's mean distance to its k_eff nearest fit points over the normalizer. A row whose
        group (episode id) is a fit group does not count that episode's fit points; None: no row is a fit frame."""
        query = _as_points(points)
        if query.shape[1] != self.points.shape[1]:
            raise ValueError(f"points have {query.shape[1]} dimensions; the manifold was fit on "
                             f"{self.points.shape[1]}")
        standardized = (query.astype(np.float64) - self.mean) / self.scale
        query_groups = None if groups is None else np.asarray(groups, dtype=np.int64)
        distances = knn_mean_distances(standardized, self.points, self.k, query_groups, self.groups,
                                       self.point_norms)
        return distances / self.normalizer

    def to_bytes(self) -> bytes:
        """An .npz (np.load(allow_pickle=False) reads it) with fixed zip dates: the same manifold, the same bytes."""
        arrays = {"raw_points": self.raw_points, "mean": self.mean, "scale": self.scale, "groups": self.groups,
                  "k": np.int64(self.k), "distance_mean": np.float64(self.distance_mean),
                  "distance_sd": np.float64(self.distance_sd)}
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_STORED) as archive:
            for name in _ARRAYS:
                with archive.open(zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE), "w",
                                  force_zip64=True) as handle:
                    np.lib.format.write_array(handle, np.asarray(arrays[name]), allow_pickle=False)
        return buffer.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Manifold:
        with np.load(io.BytesIO(data), allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in _ARRAYS}
        mean, scale = arrays["mean"], arrays["scale"]
        standardized = (arrays["raw_points"].astype(np.float64) - mean) / scale
        return cls(arrays["raw_points"], mean, scale, standardized, arrays["groups"], int(arrays["k"]),
                   float(arrays["distance_mean"]), float(arrays["distance_sd"]))


def standardization(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean, scale) per dimension, float64; scale = the population sd, 1 where every value is the same (a constant
    dimension carries no information, and its rounding-level sd would blow up the division)."""
    values = points.astype(np.float64)
    mean = values.mean(axis=0)
    constant = values.max(axis=0) == values.min(axis=0)
    scale = np.where(constant, 1.0, values.std(axis=0))
    return mean, scale


def squared_norms(rows: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", rows, rows)


def knn_mean_distances(query: np.ndarray, reference: np.ndarray, k: int, query_groups: np.ndarray | None,
                       reference_groups: np.ndarray, reference_norms: np.ndarray | None = None) -> np.ndarray:
    """(M,) mean Euclidean distance from each query row to its k_eff nearest reference rows, where a row with a
    group skips the reference rows of the same group, and k_eff = min(k, the reference rows it may use)."""
    count = reference.shape[0]
    take = min(k, count)
    reference_norms = squared_norms(reference) if reference_norms is None else reference_norms
    chunk = max(1, CHUNK_ELEMENTS // max(count, 1))
    result = np.empty(query.shape[0], dtype=np.float64)
    for start in range(0, query.shape[0], chunk):
        rows = query[start:start + chunk]
        squared = squared_norms(rows)[:, None] + reference_norms[None, :] - 2.0 * (rows @ reference.T)
        distances = np.sqrt(np.maximum(squared, 0.0))
        available = np.full(rows.shape[0], count, dtype=np.int64)
        if query_groups is not None:
            same = query_groups[start:start + chunk, None] == reference_groups[None, :]
            distances[same] = np.inf
            available -= same.sum(axis=1)
        result[start:start + chunk] = _mean_of_nearest(distances, np.minimum(available, take), take)
    return result


def _mean_of_nearest(distances: np.ndarray, k_eff: np.ndarray, take: int) -> np.ndarray:
    """Per row the mean of its k_eff[row] smallest distances (added smallest first); NaN where k_eff is 0."""
    if take < distances.shape[1]:
        distances = np.partition(distances, take - 1, axis=1)[:, :take]
    nearest = np.sort(distances, axis=1)[:, :take]
    nearest = np.where(np.arange(take)[None, :] < k_eff[:, None], nearest, 0.0)
    totals = np.cumsum(nearest, axis=1)[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(k_eff > 0, totals / np.maximum(k_eff, 1), np.nan)


def _as_points(points: np.ndarray) -> np.ndarray:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[0] == 0:
        raise ValueError(f"points must be a non-empty (N, D) array, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("points hold NaN or infinite values")
    return array


def episode_costs(frame_costs: np.ndarray, episode_index: np.ndarray, episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(per-episode mean cost (NaN where an episode has no frame), frames per episode) for frames whose episode
    is `episode_index` (M,) in 0..episodes-1; each mean adds its frames in their given order."""
    frames = np.bincount(episode_index, minlength=episodes)
    means = np.full(episodes, np.nan)
    order = np.argsort(episode_index, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(frames)])
    for episode in np.flatnonzero(frames):
        means[episode] = frame_costs[order[bounds[episode]:bounds[episode + 1]]].mean()
    return means, frames
