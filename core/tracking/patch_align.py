"""Affine patch alignment of many tracks at once against each track's reference view.

Frame-to-frame KLT errors add up along a track, and a translation-only match against an older view
drifts with the patch's perspective distortion. Aligning each track's reference patch (taken where
the track started) with a full affine warp and a gain/bias normalisation keeps a track's error that
of one match, however old the track is. Inverse compositional Gauss-Newton (Baker & Matthews): the
Jacobian and Hessian live on the fixed reference patch, so an iteration costs one image lookup.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Patches:
    """Reference patches of N tracks: normalised grey levels (N, P); the Gauss-Newton update images
    (N, 6, P), the inverse Hessian times the steepest-descent images, so that an iteration's step
    in the 6 affine parameters is one product with the patch's error; and each track's current 2×2
    linear part of the reference-patch → image warp."""

    template: np.ndarray
    update: np.ndarray
    linear: np.ndarray

    def __len__(self) -> int:
        return len(self.template)

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return self.template, self.update, self.linear

    def take(self, index) -> "Patches":
        return Patches(*(a[index] for a in self._arrays()))

    def put(self, index, other: "Patches") -> None:
        """Replace the patches at `index` by `other`'s (in place)."""
        for mine, theirs in zip(self._arrays(), other._arrays()):
            mine[index] = theirs

    def extend(self, other: "Patches") -> "Patches":
        return Patches(*(np.concatenate([a, b]) for a, b in zip(self._arrays(), other._arrays())))


def offsets(radius: int, step: int) -> np.ndarray:
    """Sample offsets (P, 2) of a (2·radius+1)² px patch, every step-th pixel in x and y: a sparse
    grid keeps a large patch's support (robust to noise and blur) at a small patch's cost."""
    r = np.arange(-radius, radius + 1, step, dtype=np.float32)
    gy, gx = np.meshgrid(r, r, indexing="ij")
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def empty(grid: np.ndarray) -> Patches:
    p = len(grid)
    return Patches(np.zeros((0, p), np.float32), np.zeros((0, 6, p), np.float32), np.zeros((0, 2, 2), np.float32))


def _sample(gray: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    return cv2.remap(gray, map_x.astype(np.float32, copy=False), map_y.astype(np.float32, copy=False),
                     cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _normalise(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero mean, unit spread per row (gain and bias invariance), in place; returns the values and the spreads."""
    values -= values.mean(axis=1, keepdims=True)
    spread = np.sqrt(np.einsum("np,np->n", values, values) / values.shape[1])[:, None] + 1e-3
    values /= spread
    return values, spread


def make(gray: np.ndarray, xy: np.ndarray, grid: np.ndarray, damping: float = 1e-3) -> Patches:
    """Reference patches centred at xy (N, 2) in a float32 grey image, sampled at the grid offsets.

    The affine part of the Hessian is damped (relative to the translation part) so that patches
    with one dominant gradient direction keep a well-posed solve."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    x, y = grid[:, 0], grid[:, 1]
    # grey levels and central differences at the grid offsets
    probe = np.array([[0, 0], [1, 0], [-1, 0], [0, 1], [0, -1]], np.float32)
    px = xy[:, None, 0:1] + x[None, None, :] + probe[None, :, 0:1]
    py = xy[:, None, 1:2] + y[None, None, :] + probe[None, :, 1:2]
    vals = _sample(gray, px.reshape(len(xy), -1), py.reshape(len(xy), -1)).reshape(len(xy), 5, -1)
    template, spread = _normalise(vals[:, 0])
    tx = 0.5 * (vals[:, 1] - vals[:, 2]) / spread
    ty = 0.5 * (vals[:, 3] - vals[:, 4]) / spread
    steepest = np.stack([tx * x, tx * y, ty * x, ty * y, tx, ty], axis=1).astype(np.float32)
    steepest -= steepest.mean(axis=2, keepdims=True)  # the bias is normalised away
    hessian = steepest @ steepest.transpose(0, 2, 1)
    trans = 0.5 * (hessian[:, 4, 4] + hessian[:, 5, 5])
    reach = float((grid ** 2).sum(axis=1).max())
    for i in range(4):
        hessian[:, i, i] += damping * trans * reach
    h_inv = np.linalg.inv(hessian.astype(np.float64) + 1e-9 * np.eye(6)).astype(np.float32)
    linear = np.repeat(np.eye(2, dtype=np.float32)[None], len(xy), axis=0)
    return Patches(template.astype(np.float32), h_inv @ steepest, linear)


def align(gray: np.ndarray, patches: Patches, xy: np.ndarray, grid: np.ndarray, iterations: int = 6,
          stop_px: float = 0.01, converged_px: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Align every reference patch to the image starting at xy (N, 2) and the patches' current
    linear parts. Returns the aligned centres (N, 2), linear parts (N, 2, 2) and the zero-normalised
    cross-correlation of each aligned patch with its reference (1 is a perfect match; NaN where the
    last step still moved more than converged_px)."""
    n = len(patches)
    grid_t = np.ascontiguousarray(grid.T)  # (2, P): the warp's sample maps are two matrix products
    linear = patches.linear.astype(np.float32).copy()
    centre = np.asarray(xy, np.float32).reshape(-1, 2).copy()
    error = np.zeros((n, len(grid)), np.float32)
    last_move = np.zeros(n, np.float32)
    pool, sub = np.arange(n), patches  # tracks still iterating (re-gathered when half of them are done)
    for _ in range(iterations):
        lin, t = linear[pool], centre[pool]
        map_x = lin[:, 0] @ grid_t
        map_x += t[:, 0:1]
        map_y = lin[:, 1] @ grid_t
        map_y += t[:, 1:2]
        e, _ = _normalise(_sample(gray, map_x, map_y))
        e -= sub.template
        error[pool] = e
        step = np.einsum("nkp,np->nk", sub.update, e)
        linear[pool], move = _compose_inverse(lin, step)
        centre[pool] = t + move
        last_move[pool] = np.linalg.norm(move, axis=1)
        going = last_move[pool] >= stop_px
        if not going.any():
            break
        if going.mean() < 0.5:
            pool, sub = pool[going], sub.take(going)
    zncc = 1.0 - 0.5 * (error ** 2).mean(axis=1)
    zncc[last_move > converged_px] = np.nan
    return centre, linear, zncc


def _compose_inverse(linear: np.ndarray, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The warp W composed with the inverse of the increment D = [[1+p0, p1, p4], [p2, 1+p3, p5]]
    (W <- W o D^-1): the new linear parts (N, 2, 2) and the centres' moves (N, 2)."""
    a, b, c, d = 1 + step[:, 0], step[:, 1], step[:, 2], 1 + step[:, 3]
    det = a * d - b * c
    d_inv = np.empty((len(step), 2, 2), np.float32)
    d_inv[:, 0, 0], d_inv[:, 0, 1], d_inv[:, 1, 0], d_inv[:, 1, 1] = d / det, -b / det, -c / det, a / det
    new_linear = np.einsum("nij,njk->nik", linear, d_inv)
    move = -np.einsum("nij,nj->ni", new_linear, step[:, 4:6])
    return new_linear, move
