"""A second chance for clusters that fit no gallery entry: join what sparse sampling split, split what it joined.

Euclidean clustering links points closer than one distance for the whole cloud, so a large object seen by a few
dozen tracks can fall apart into pieces that each fit nothing, and two objects a few centimetres apart can be
chained into one cluster that fits nothing (orbit_960d: a can and a foam brick 3.7 cm apart, linked at 2.6 cm).
Regrouping never changes a cluster that already fits. A union is kept only when the gallery accepts it; a split is
kept either way, since the parts of a cluster that falls apart at a shorter link are better unknown objects too
(their occluders do not bridge the gap).
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.spatial import cKDTree

from .fitting_cluster import Cluster, ClusterList, euclidean_clusters
from .progress import CancelFn, check_cancel

#: fit(cluster) → (view, candidates, FittedObject): the fitter's search and decision for one cluster.
FitFn = Callable[[Cluster], tuple]


class Regrouping:
    """Merge repairs on `clusters` (`find_clusters`' list, which the caller keeps; repairs edit it and the
    outcome in place)."""

    merge_factor = 1.5  # pieces of one object may lie this many linking distances apart (6 cm at most, metric)
    split_factor = 0.75  # objects chained by a few stray points part at this fraction of the linking distance
    min_part_share = 0.15  # of the cluster's points, for each part of a split

    def __init__(self, points: np.ndarray, clusters: ClusterList, metric: bool, min_points: int):
        self.points = points
        self.clusters = clusters
        self.min_points = min_points
        gap = self.merge_factor * clusters.link
        self.max_gap = min(gap, 0.06) if metric else gap
        clustered = np.concatenate([c.indices for c in clusters if c is not None] + [np.zeros(0, np.int64)])
        self.spare = np.setdiff1d(clusters.candidates, clustered)  # object points in no cluster
        self._spare_tree = cKDTree(points[self.spare]) if len(self.spare) else None

    @staticmethod
    def _unfitted(outcome: dict) -> list[int]:
        return [i for i, (_, _, obj) in outcome.items() if obj.gallery_id is None]

    def merge_fragments(self, outcome: dict, fit: FitFn, should_cancel: CancelFn) -> None:
        """An unfitted cluster is fitted again with the spare points linked to it, then with a neighbouring
        unfitted cluster on the same support (and the spare points near either); a union the gallery accepts
        replaces its parts (an absorbed cluster becomes None)."""
        pts = self.points
        unfitted = [i for i in self._unfitted(outcome) if not self._try_union([i], outcome, fit)]
        pairs = []
        for n, a in enumerate(unfitted):
            tree = cKDTree(pts[self.clusters[a].indices])
            for b in unfitted[n + 1:]:
                if self.clusters[b].support is self.clusters[a].support:
                    gap = float(tree.query(pts[self.clusters[b].indices])[0].min())
                    if gap < self.max_gap:
                        pairs.append((gap, a, b))
        for _, a, b in sorted(pairs):
            check_cancel(should_cancel)
            if all(self.clusters[k] is not None and outcome[k][2].gallery_id is None for k in (a, b)):
                self._try_union([a, b], outcome, fit)

    def split_chained(self, outcome: dict, fit: FitFn, should_cancel: CancelFn) -> None:
        """An unfitted cluster that falls apart at a shorter linking distance is replaced by its parts, each
        fitted by itself (points in groups too small to be parts join the part nearest them)."""
        for i in self._unfitted(outcome):
            check_cancel(should_cancel)
            cluster = self.clusters[i]
            pts = self.points[cluster.indices]
            # parts are objects only when large: a sparse object's own surface also frays at the shorter link
            least = max(self.min_points, self.min_part_share * len(pts))
            parts = [p for p in euclidean_clusters(pts, self.split_factor * self.clusters.link, self.min_points)
                     if len(p) >= least]
            if len(parts) < 2:
                continue
            label = np.full(len(pts), -1)
            for k, p in enumerate(parts):
                label[p] = k
            rest = np.flatnonzero(label < 0)
            if len(rest):
                placed = np.flatnonzero(label >= 0)
                label[rest] = label[placed[cKDTree(pts[placed]).query(pts[rest])[1]]]
            pieces = [Cluster(cluster.indices[label == k], cluster.support) for k in range(len(parts))]
            results = [fit(piece) for piece in pieces]
            self.clusters[i], outcome[i] = pieces[0], results[0]
            for piece, result in zip(pieces[1:], results[1:]):
                self.clusters.append(piece)
                outcome[len(self.clusters) - 1] = result

    def _near_spare(self, idx: np.ndarray, hops: int = 3) -> np.ndarray:
        """Spare points linked to `idx` through chains of at most `hops` gaps under max_gap."""
        taken = np.zeros(len(self.spare), dtype=bool)
        front = self.points[idx]
        for _ in range(hops if self._spare_tree is not None else 0):
            hits = self._spare_tree.query_ball_point(front, self.max_gap)
            new = np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits] + [np.zeros(0, np.int64)]))
            new = new[~taken[new]]
            if not len(new):
                break
            taken[new] = True
            front = self.points[self.spare[new]]
        return self.spare[taken]

    def _try_union(self, parts: list[int], outcome: dict, fit: FitFn) -> bool:
        idx = np.concatenate([self.clusters[k].indices for k in parts])
        extra = self._near_spare(idx)
        if len(parts) == 1 and not len(extra):
            return False
        union = Cluster(np.unique(np.concatenate([idx, extra])), self.clusters[parts[0]].support)
        result = fit(union)
        if result[2].gallery_id is None:
            return False
        self.clusters[parts[0]] = union
        outcome[parts[0]] = result
        for k in parts[1:]:
            self.clusters[k] = None
            del outcome[k]
        return True
