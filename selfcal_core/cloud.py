"""The end-effector point cloud P^e with its bounding-sphere clusters (numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["EndEffectorCloud"]


@dataclass(frozen=True)
class EndEffectorCloud:
    """P^e in the end-effector frame, grouped into clusters with bounding spheres so that the
    filter kernel can skip clusters whose SDF lower bound cannot beat the current minimum.

    points: (L, 3) float32, m, ordered cluster by cluster.
    cluster_start, cluster_count: (K,) int32 index ranges into `points`.
    cluster_center: (K, 3) float32, m; cluster_radius: (K,) float32, m (max member distance).
    center: (3,) float32 and radius: float, bounding sphere of all points."""

    points: np.ndarray
    cluster_start: np.ndarray
    cluster_count: np.ndarray
    cluster_center: np.ndarray
    cluster_radius: np.ndarray
    center: np.ndarray
    radius: float

    @staticmethod
    def from_points(points: np.ndarray, cluster_size: int = 16) -> "EndEffectorCloud":
        points = np.asarray(points, dtype=np.float64)
        k = max(1, int(np.ceil(len(points) / cluster_size)))
        # Seeds by farthest-point sampling, members by nearest seed: compact clusters.
        seeds = [0]
        d2 = np.sum((points - points[0]) ** 2, axis=1)
        for _ in range(1, k):
            seeds.append(int(np.argmax(d2)))
            d2 = np.minimum(d2, np.sum((points - points[seeds[-1]]) ** 2, axis=1))
        label = np.argmin(np.sum((points[:, None, :] - points[None, seeds, :]) ** 2, axis=2), axis=1)
        order = np.argsort(label, kind="stable")
        points, label = points[order], label[order]
        starts, centers, radii, counts = [], [], [], []
        for c in range(k):
            idx = np.nonzero(label == c)[0]
            if len(idx) == 0:
                continue
            ctr = points[idx].mean(axis=0)
            starts.append(idx[0])
            counts.append(len(idx))
            centers.append(ctr)
            radii.append(np.max(np.linalg.norm(points[idx] - ctr, axis=1)))
        center = 0.5 * (points.min(axis=0) + points.max(axis=0))
        return EndEffectorCloud(
            points=points.astype(np.float32),
            cluster_start=np.asarray(starts, dtype=np.int32),
            cluster_count=np.asarray(counts, dtype=np.int32),
            cluster_center=np.asarray(centers, dtype=np.float32),
            cluster_radius=np.asarray(radii, dtype=np.float32) + 1e-6,
            center=center.astype(np.float32),
            radius=float(np.max(np.linalg.norm(points - center, axis=1))) + 1e-6,
        )
