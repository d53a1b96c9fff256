"""More points inside a box of the scene: textured pixels followed through a few views and triangulated with
the KNOWN cameras.

Why: the tracker keeps a few hundred well-spread tracks for the whole scene, so a hand-sized object gets
tens of noisy points, too few for a gallery fit. For each box, reference frames are spread over the
directions the box was seen from, and each gets a chain of neighbouring frames a few degrees apart (in clip
order, so consecutive views look alike). In the reference, the most textured pixel of every small grid cell
inside the box's projection (colour structure tensor) is followed along the chain with pyramidal KLT, seeded
by the projection of the current depth estimate (the depth of the nearest tracked point in the box at first,
then the point triangulated from the views so far), and kept in a view only if KLT returns forward-backward and
the patch still looks like the reference's. Each point is triangulated from every view that kept it (linear
least squares, then Gauss-Newton on the point alone, dropping views beyond the reprojection limit); only points
seen in enough views, reprojecting within the limit, with a wide enough triangulation angle and inside the grown
box are kept, so a textureless or empty region yields no points rather than invented ones.

Measured accuracy is about a pixel's footprint: windows that straddle an object's outline (or a crease) give
points a little off the surface, which is why the KLT window is small.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .camera import Intrinsics, invert_rigid, project
from .footage import FootageInfo, iter_frames
from .progress import CancelFn, ProgressFn, check_cancel, never_cancel, no_progress
from .reconstruction import Reconstruction


@dataclass
class DensifyOptions:
    grow_frac: float = 0.1  # the box grows by this fraction of its size on every side
    max_references: int = 6  # reference views per box, spread over the directions it was seen from
    reference_spacing_deg: float = 16.0  # ... about this far apart
    chain_step_deg: float = 2.5  # neighbouring views in a chain differ by at least this (seen from the box)
    chain_span_deg: float = 12.0  # ... and lie within this of their reference
    max_views_per_side: int = 4  # chain frames before and after the reference
    max_corners: int = 3000  # per reference view
    corner_quality: float = 0.01  # of the region's most textured pixel: low, the checks below sort them out
    corner_spacing_px: float = 2.0  # one point per cell of this size (working resolution)
    corner_block_px: int = 5
    colour: bool = True  # texture and KLT on the colour image (chroma-only texture counts)
    klt_window_px: int = 7  # small: windows straddling an object's outline give points between it and the background
    klt_levels: int = 3
    max_forward_backward_px: float = 0.5  # KLT there and back must return within this
    min_ncc: float = 0.8  # patch similarity to the reference in every view (occlusion edges, mismatches)
    max_reprojection_px: float = 1.0  # full-resolution pixels, in every kept view
    min_views: int = 3
    min_angle_deg: float = 3.0  # widest angle between two of a point's rays
    min_box_px: float = 16.0  # frames where the box projects smaller than this are not used
    min_box_in_image: float = 0.6  # of points spread through the box, the fraction a usable frame must see
    max_image_side: int = 1280  # larger footage is processed downscaled (the selected frames are held in memory)


@dataclass
class DenseResult:
    """Points in the reconstruction's world; points_error_px is the largest reprojection error over the views.
    view_frames (N, K) holds the frames each point was matched in (-1 pads): the cameras that saw it, whose
    lines of sight to it the occluders use as free-space evidence."""

    points_xyz: np.ndarray
    points_rgb: np.ndarray
    points_error_px: np.ndarray
    n_views: np.ndarray
    triangulation_angle_deg: np.ndarray
    view_frames: np.ndarray
    reference_frames: list[int] = field(default_factory=list)
    frames_used: list[int] = field(default_factory=list)

    @classmethod
    def empty(cls) -> "DenseResult":
        return cls(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(0, np.int64), np.zeros(0),
                   np.zeros((0, 1), np.int64))

    def __len__(self) -> int:
        return len(self.points_xyz)

    def above(self, floor_z: float) -> "DenseResult":
        """The points higher than `floor_z` (Z-up world)."""
        keep = self.points_xyz[:, 2] > floor_z
        return DenseResult(self.points_xyz[keep], self.points_rgb[keep], self.points_error_px[keep],
                           self.n_views[keep], self.triangulation_angle_deg[keep], self.view_frames[keep],
                           self.reference_frames, self.frames_used)


@dataclass
class _Cameras:
    """The solved cameras, inverted once."""

    intr: Intrinsics
    frames: np.ndarray
    cam_from_world: np.ndarray  # (F, 4, 4)
    centres: np.ndarray  # (F, 3) in the world


@dataclass
class _Chain:
    reference: int  # index into rec.frames
    sides: list[list[int]]  # frames after and before the reference, nearest first


def densify_region(info: FootageInfo, rec: Reconstruction, bbox_world, options: DensifyOptions | None = None,
                   progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> DenseResult:
    """Extra points on whatever lies inside the axis-aligned box `bbox_world` = (min(3,), max(3,)) of rec's world."""
    return densify_regions(info, rec, [bbox_world], options, progress, should_cancel)[0]


def densified_points(info: FootageInfo, rec: Reconstruction, boxes: list, options: DensifyOptions | None = None,
                     progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Extra points for every box, stacked: (points (N, 3) in rec's world, source_index (N,) = the box's index)."""
    results = densify_regions(info, rec, boxes, options, progress, should_cancel)
    points = np.concatenate([r.points_xyz for r in results]) if results else np.zeros((0, 3))
    source = np.concatenate([np.full(len(r), i, np.int64) for i, r in enumerate(results)]) if results else \
        np.zeros(0, np.int64)
    return points.reshape(-1, 3), source


def boxes_above_supports(planes: list, labels=("table",), height_frac: float = 0.4) -> list:
    """Boxes over the outlines of the (horizontal, Z-up world) planes labelled `labels`, from just under the plane
    up to `height_frac` of the outline's shorter side: where objects standing on a table must be.

    Why: on tracker clouds the sparse points of small objects are too few and too noisy to form clusters of their
    own (the demo clip's clusters are room-sized blobs), so densifying cluster boxes alone misses them.
    """
    boxes = []
    for plane in planes:
        if getattr(plane, "label", "") not in labels or len(plane.polygon) < 3:
            continue
        outline = np.asarray(plane.polygon, dtype=np.float64)
        lo, hi = outline.min(axis=0), outline.max(axis=0)
        height = height_frac * float(min(hi[:2] - lo[:2]))
        boxes.append((np.r_[lo[:2], lo[2] - 0.05 * height], np.r_[hi[:2], hi[2] + height]))
    return boxes


def with_dense_points(rec: Reconstruction, results: list[DenseResult]) -> Reconstruction:
    """The reconstruction with the dense points appended after the tracked ones (which keep their indices and
    observations), so cluster indices into the combined cloud stay valid for the later stages."""
    parts = [r for r in results if len(r)]
    if not parts:
        return rec
    return Reconstruction(
        rec.intrinsics, rec.frames, rec.world_from_cv_cam, rec.frame_error_px, rec.frame_track_count,
        np.concatenate([rec.points_xyz] + [r.points_xyz for r in parts]),
        np.concatenate([rec.points_rgb] + [r.points_rgb for r in parts]),
        np.concatenate([rec.points_error_px] + [r.points_error_px for r in parts]),
        rec.observations, rec.mode,
        dict(rec.quality, dense_points=int(rec.quality.get("dense_points", 0) + sum(len(r) for r in parts))),
        rec.moving_observations)


def densify_regions(info: FootageInfo, rec: Reconstruction, boxes: list, options: DensifyOptions | None = None,
                    progress: ProgressFn = no_progress, should_cancel: CancelFn = never_cancel) -> list[DenseResult]:
    """One DenseResult per box; the frames all boxes need are decoded in a single pass over the footage."""
    opts = options or DensifyOptions()
    boxes = [_grown(b, opts.grow_frac) for b in boxes]
    if rec.mode != "full" or not boxes:  # a tripod solve has no parallax to triangulate from
        return [DenseResult.empty() for _ in boxes]
    cams = _Cameras(rec.intrinsics, rec.frames, invert_rigid(rec.world_from_cv_cam), rec.world_from_cv_cam[:, :3, 3])
    plans = [_plan(cams, lo, hi, opts) for lo, hi in boxes]
    wanted = sorted({int(rec.frames[i]) for chains in plans for c in chains
                     for i in [c.reference, *c.sides[0], *c.sides[1]]})
    if not wanted:
        return [DenseResult.empty() for _ in boxes]
    scale = min(1.0, opts.max_image_side / max(info.width, info.height))
    references = {int(rec.frames[c.reference]) for chains in plans for c in chains}
    images, colour = {}, {}  # what KLT follows; BGR of the references (point colours)
    progress(0.0, f"reading {len(wanted)} frames to densify {len(boxes)} region(s)")
    for n, (frame, img) in enumerate(iter_frames(info, frames=wanted, scale=scale)):
        check_cancel(should_cancel)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        images[frame] = img if opts.colour else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if frame in references:
            colour[frame] = img
        progress(0.4 * (n + 1) / len(wanted), "reading frames")
    out = []
    for k, ((lo, hi), chains) in enumerate(zip(boxes, plans)):
        check_cancel(should_cancel)
        sparse = rec.points_xyz[np.all((rec.points_xyz >= lo) & (rec.points_xyz <= hi), axis=1)]
        parts = [_densify_chain(cams, c, images, colour, scale, lo, hi, sparse, opts) for c in chains]
        parts = [p for p in parts if len(p)]
        result = _concatenate(parts)
        result.reference_frames = [int(cams.frames[c.reference]) for c in chains]
        result.frames_used = sorted({int(rec.frames[i]) for c in chains for i in [c.reference, *c.sides[0], *c.sides[1]]})
        out.append(result)
        progress(0.4 + 0.6 * (k + 1) / len(boxes), f"densified region {k + 1} of {len(boxes)}: {len(result)} points")
    return out


def _grown(bbox, frac: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(v, dtype=np.float64).reshape(3) for v in bbox)
    pad = frac * (hi - lo)
    return lo - pad, hi + pad


def _box_samples(lo: np.ndarray, hi: np.ndarray, n: int = 5) -> np.ndarray:
    """An n×n×n grid through the box, corners included."""
    axes = [np.linspace(a, b, n) for a, b in zip(lo, hi)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _plan(cams: _Cameras, lo: np.ndarray, hi: np.ndarray, opts: DensifyOptions) -> list[_Chain]:
    """Reference views spread over the clip's views of the box, each with its chain of neighbours."""
    intr = cams.intr
    centre = (lo + hi) / 2.0
    visible, directions = [], []
    samples = _box_samples(lo, hi)
    for i, cam_from_world in enumerate(cams.cam_from_world):
        uv = project(intr, cam_from_world, samples)
        seen = np.all(np.isfinite(uv), axis=1)
        seen[seen] = ((uv[seen, 0] >= 0) & (uv[seen, 0] <= intr.width - 1)
                      & (uv[seen, 1] >= 0) & (uv[seen, 1] <= intr.height - 1))
        if seen.mean() < opts.min_box_in_image or np.ptp(uv[seen], axis=0).max() < opts.min_box_px:
            continue
        d = cams.centres[i] - centre
        visible.append(i)
        directions.append(d / np.linalg.norm(d))
    if len(visible) < opts.min_views:
        return []
    order = np.argsort(cams.frames[visible])
    visible = [visible[i] for i in order]
    directions = np.array(directions)[order]
    steps = np.degrees(np.arccos(np.clip(np.sum(directions[1:] * directions[:-1], axis=1), -1.0, 1.0)))
    travelled = np.concatenate([[0.0], np.cumsum(steps)])
    n_refs = int(np.clip(round(travelled[-1] / opts.reference_spacing_deg), 1, opts.max_references))
    chains = []
    positions = sorted({int(np.argmin(np.abs(travelled - travelled[-1] * (r + 0.5) / n_refs))) for r in range(n_refs)})
    for pos in positions:
        sides = []
        for step in (1, -1):
            side, last = [], directions[pos]
            j = pos + step
            while 0 <= j < len(visible) and len(side) < opts.max_views_per_side:
                if _angle_deg(directions[j], directions[pos]) > opts.chain_span_deg:
                    break
                if _angle_deg(directions[j], last) >= opts.chain_step_deg:
                    side.append(visible[j])
                    last = directions[j]
                j += step
            sides.append(side)
        if len(sides[0]) + len(sides[1]) + 1 >= opts.min_views:
            chains.append(_Chain(visible[pos], sides))
    return chains


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))


def _densify_chain(cams: _Cameras, chain: _Chain, images: dict, colour: dict, scale: float, lo, hi,
                   sparse: np.ndarray, opts: DensifyOptions) -> DenseResult:
    intr = cams.intr
    work = intr.scaled(scale) if scale != 1.0 else intr
    ref_frame = int(cams.frames[chain.reference])
    ref_img = images[ref_frame]
    cam_from_world_ref = cams.cam_from_world[chain.reference]
    mask = _box_mask(work, cam_from_world_ref, lo, hi, ref_img.shape[:2])
    ref_uv = _texture_points(ref_img, mask, opts)
    if len(ref_uv) == 0:
        return DenseResult.empty()
    views = [chain.reference, *chain.sides[0], *chain.sides[1]]
    n, n_views = len(ref_uv), len(views)
    uv_full = np.full((n, n_views, 2), np.nan)  # full-resolution pixels
    uv_full[:, 0] = _to_full(ref_uv, scale)
    rays = _normalised(intr, uv_full[:, 0])
    depth = _seed_depth(intr, cam_from_world_ref, uv_full[:, 0], sparse, lo, hi)
    seed_world = _to_world(invert_rigid(cam_from_world_ref), np.c_[rays, np.ones(n)] * depth[:, None])
    for col0, side in ((1, chain.sides[0]), (1 + len(chain.sides[0]), chain.sides[1])):
        _follow(cams, views, [0, *range(col0, col0 + len(side))], images, ref_img, ref_uv, seed_world, uv_full,
                scale, opts)
    points, err, seen, angle = _triangulate_robust(cams, views, uv_full, opts)
    keep = ((seen.sum(axis=1) >= opts.min_views) & (err <= opts.max_reprojection_px)
            & (angle >= opts.min_angle_deg) & np.all((points >= lo) & (points <= hi), axis=1))
    rgb = _sample_rgb(colour[ref_frame], ref_uv[keep])
    view_frames = np.where(seen[keep], cams.frames[views][None, :], -1).astype(np.int64)
    return DenseResult(points[keep], rgb, err[keep], seen[keep].sum(axis=1), angle[keep], view_frames)


def _box_mask(work: Intrinsics, cam_from_world: np.ndarray, lo, hi, shape) -> np.ndarray:
    """The pixels whose rays can meet the box: the hull of its projection (the part in front of the camera)."""
    uv = project(work, cam_from_world, _box_samples(lo, hi))
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    mask = np.zeros(shape, np.uint8)
    if len(uv) >= 3:
        limit = 4.0 * max(shape)  # far outside the frame: keep int32 drawing exact where it matters
        cv2.fillConvexPoly(mask, cv2.convexHull(np.round(np.clip(uv, -limit, limit)).astype(np.int32)), 255)
    return mask


def _seed_depth(intr: Intrinsics, cam_from_world: np.ndarray, uv: np.ndarray, sparse: np.ndarray, lo, hi) -> np.ndarray:
    """A first depth for each pixel: the tracked point inside the box that projects nearest (large boxes hold
    surfaces at many depths), else the box centre's depth."""
    centre = cam_from_world[:3, :3] @ ((lo + hi) / 2.0) + cam_from_world[:3, 3]
    depth = np.full(len(uv), centre[2])
    if len(sparse) >= 3:
        cam = sparse @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
        front = cam[:, 2] > 0
        if front.sum() >= 3:
            _, nearest = cKDTree(project(intr, cam_from_world, sparse[front])).query(uv)
            depth = cam[front][nearest, 2]
    return depth


def _follow(cams: _Cameras, views: list[int], cols: list[int], images: dict, ref_img: np.ndarray,
            ref_uv: np.ndarray, seed_world: np.ndarray, uv_full: np.ndarray, scale: float, opts: DensifyOptions) -> None:
    """KLT the reference points through the views of one side of a chain (columns `cols[1:]` of uv_full).

    Each view is seeded with the projection of the point triangulated from the views so far (the seed depth
    at first); a point is dropped for the rest of the side once it fails the forward-backward or the
    patch-similarity check.
    """
    lk = dict(winSize=(opts.klt_window_px, opts.klt_window_px), maxLevel=opts.klt_levels,
              criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    half = opts.klt_window_px // 2
    ref_patch = _patches(ref_img, ref_uv, half)
    alive = np.ones(len(ref_uv), bool)
    prev_img, prev_uv = ref_img, ref_uv.copy()
    for k, col in enumerate(cols[1:], start=1):
        idx = np.flatnonzero(alive)
        if len(idx) == 0:
            return
        if k >= 2:
            seeds, _ = _triangulate(cams, [views[c] for c in cols[:k]], uv_full[idx][:, cols[:k]], iterations=1)
        else:
            seeds = seed_world[idx]
        view = views[col]
        guess = _to_work(project(cams.intr, cams.cam_from_world[view], seeds), scale)
        src_img, src_uv = prev_img, prev_uv[idx]  # consecutive views look most alike
        guess = np.where(np.isfinite(guess), guess, src_uv).astype(np.float32)
        img = images[int(cams.frames[view])]
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(src_img, img, src_uv.reshape(-1, 1, 2), guess.reshape(-1, 1, 2),
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(img, src_img, nxt, src_uv.reshape(-1, 1, 2).copy(),
                                                 flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
        nxt, back = nxt.reshape(-1, 2), back.reshape(-1, 2)
        h, w = img.shape[:2]
        ok = ((st.ravel() == 1) & (st_b.ravel() == 1)
              & (np.linalg.norm(back - src_uv, axis=1) < opts.max_forward_backward_px)
              & (nxt[:, 0] >= half) & (nxt[:, 0] <= w - 1 - half) & (nxt[:, 1] >= half) & (nxt[:, 1] <= h - 1 - half))
        if opts.min_ncc > -1.0 and ok.any():
            ok[ok] = _ncc(ref_patch[idx[ok]], _patches(img, nxt[ok], half)) >= opts.min_ncc
        alive[idx[~ok]] = False
        uv_full[idx[ok], col] = _to_full(nxt[ok], scale)
        prev_uv[idx[ok]] = nxt[ok]
        prev_img = img


def _patches(img: np.ndarray, uv: np.ndarray, half: int) -> np.ndarray:
    """(N, 2·half+1, 2·half+1, C) float32 patches centred on sub-pixel positions (bilinear)."""
    offsets = np.arange(-half, half + 1, dtype=np.float32)
    size = len(offsets)
    map_x = (uv[:, 0, None, None] + offsets[None, None, :]).repeat(size, axis=1).reshape(-1, size)
    map_y = (uv[:, 1, None, None] + offsets[None, :, None]).repeat(size, axis=2).reshape(-1, size)
    out = cv2.remap(img, map_x.astype(np.float32), map_y.astype(np.float32), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.astype(np.float32).reshape(len(uv), size, size, -1)


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean normalised cross-correlation of patch pairs (each channel centred on its own mean)."""
    a = a - a.mean(axis=(1, 2), keepdims=True)
    b = b - b.mean(axis=(1, 2), keepdims=True)
    num = (a * b).sum(axis=(1, 2, 3))
    den = np.sqrt((a * a).sum(axis=(1, 2, 3)) * (b * b).sum(axis=(1, 2, 3)))
    return num / np.maximum(den, 1e-6)


def _texture_points(img: np.ndarray, mask: np.ndarray, opts: DensifyOptions) -> np.ndarray:
    """The most textured pixel of every grid cell inside the mask (structure tensor's smaller eigenvalue,
    summed over colour channels), where it reaches `corner_quality` of the region's best."""
    f = img.astype(np.float32).reshape(img.shape[0], img.shape[1], -1)
    gx, gy = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3)
    gx, gy = gx.reshape(f.shape), gy.reshape(f.shape)
    block = (opts.corner_block_px, opts.corner_block_px)
    sxx = cv2.boxFilter((gx * gx).sum(axis=2), -1, block)
    syy = cv2.boxFilter((gy * gy).sum(axis=2), -1, block)
    sxy = cv2.boxFilter((gx * gy).sum(axis=2), -1, block)
    lam = 0.5 * (sxx + syy) - np.sqrt(0.25 * (sxx - syy) ** 2 + sxy**2)
    lam[mask == 0] = 0.0
    if lam.max() <= 0:
        return np.zeros((0, 2), np.float32)
    # a large region gets its budget spread evenly, not spent on its most textured part
    cell = max(int(round(max(opts.corner_spacing_px, np.sqrt(np.count_nonzero(mask) / opts.max_corners)))), 1)
    h, w = (lam.shape[0] // cell) * cell, (lam.shape[1] // cell) * cell
    cells = lam[:h, :w].reshape(h // cell, cell, w // cell, cell).transpose(0, 2, 1, 3).reshape(h // cell, w // cell, -1)
    best = cells.argmax(axis=2)
    value = np.take_along_axis(cells, best[..., None], axis=2)[..., 0]
    rows, cols = np.nonzero(value >= opts.corner_quality * lam.max())
    order = np.argsort(-value[rows, cols])[: opts.max_corners]
    rows, cols, best = rows[order], cols[order], best[rows[order], cols[order]]
    return np.stack([cols * cell + best % cell, rows * cell + best // cell], axis=1).astype(np.float32)


def _to_full(uv_work: np.ndarray, scale: float) -> np.ndarray:
    return (np.asarray(uv_work, np.float64) + 0.5) / scale - 0.5


def _to_work(uv_full: np.ndarray, scale: float) -> np.ndarray:
    return (np.asarray(uv_full, np.float64) + 0.5) * scale - 0.5


def _normalised(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """Undistorted normalised image coordinates (x/z, y/z) of full-resolution pixels."""
    pts = np.asarray(uv, np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, intr.K, intr.opencv_dist()).reshape(-1, 2)


def _to_world(world_from_cam: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    return points_cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def _triangulate(cams: _Cameras, view_idx: list[int], uv: np.ndarray, valid: np.ndarray | None = None,
                 iterations: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Multi-view points from (N, V, 2) full-resolution pixels (NaN = unseen): linear least squares (DLT with
    the point's w = 1), then Gauss-Newton on the point's normalised-image residuals.

    Returns (points (N, 3), per-view reprojection error in pixels (N, V), NaN where unused).
    """
    n, v = uv.shape[:2]
    valid = np.all(np.isfinite(uv), axis=2) if valid is None else valid
    xy = np.zeros((n, v, 2))
    for j in range(v):
        if valid[:, j].any():
            xy[valid[:, j], j] = _normalised(cams.intr, uv[valid[:, j], j])
    cam_from_world = cams.cam_from_world[view_idx]  # (V, 4, 4)
    origin = cams.centres[view_idx].mean(axis=0)  # solve about the cameras' mean: better conditioned
    rot = cam_from_world[:, :3, :3]
    t = cam_from_world[:, :3, 3] + rot @ origin
    w = valid.astype(np.float64)[:, :, None]
    # x·(r3·X + t3) − (r1·X + t1) = 0 and likewise for y: two linear equations per view
    a = xy[..., :, None] * rot[None, :, 2:3, :] - rot[None, :, :2, :]  # (N, V, 2, 3)
    b = -(xy * t[None, :, 2:3] - t[None, :, :2])  # (N, V, 2)
    x = _weighted_solve(a, b, w)
    for _ in range(iterations):
        pc = np.einsum("vij,nj->nvi", rot, x) + t[None]
        z = np.where(np.abs(pc[..., 2]) > 1e-12, pc[..., 2], 1e-12)
        r = pc[..., :2] / z[..., None] - xy  # (N, V, 2)
        dproj = np.zeros((n, v, 2, 3))
        dproj[..., 0, 0] = dproj[..., 1, 1] = 1.0 / z
        dproj[..., 0, 2] = -pc[..., 0] / z**2
        dproj[..., 1, 2] = -pc[..., 1] / z**2
        step = _weighted_solve(dproj @ rot[None], -r, w)
        x = np.where(np.isfinite(step).all(axis=1, keepdims=True), x + step, x)
    x = x + origin
    err = np.full((n, v), np.nan)
    for j in range(v):
        if valid[:, j].any():
            pred = project(cams.intr, cam_from_world[j], x[valid[:, j]])
            err[valid[:, j], j] = np.linalg.norm(pred - uv[valid[:, j], j], axis=1)
    return x, err


def _weighted_solve(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per point, the least-squares solution of Σ_views w·‖a·x − b‖²: a (N, V, 2, 3), b (N, V, 2), w (N, V, 1)."""
    n = len(a)
    aw = (a * w[..., None]).reshape(n, -1, 3)
    lhs = aw.transpose(0, 2, 1) @ a.reshape(n, -1, 3) + 1e-12 * np.eye(3)
    rhs = aw.transpose(0, 2, 1) @ b.reshape(n, -1, 1)
    return np.linalg.solve(lhs, rhs)[..., 0]


def _triangulate_robust(cams: _Cameras, views: list[int], uv: np.ndarray, opts: DensifyOptions):
    """Triangulate, then drop each point's worst view while it exceeds the limit (down to min_views), re-triangulate.

    Returns points, the largest remaining error, the views used (N, V) and the widest ray angle in degrees.
    """
    valid = np.all(np.isfinite(uv), axis=2)
    enough = valid.sum(axis=1) >= 2
    n = len(uv)
    points, err_max = np.full((n, 3), np.nan), np.full(n, np.inf)
    angle = np.zeros(n)
    if not enough.any():
        return points, err_max, valid & False, angle
    sub_uv, sub_valid = uv[enough], valid[enough]
    for _ in range(3):
        x, err = _triangulate(cams, views, sub_uv, sub_valid)
        worst = np.nanargmax(np.where(sub_valid, err, -1.0), axis=1)
        worst_err = err[np.arange(len(err)), worst]
        drop = (worst_err > opts.max_reprojection_px) & (sub_valid.sum(axis=1) > opts.min_views)
        if not drop.any():
            break
        sub_valid = sub_valid.copy()
        sub_valid[np.flatnonzero(drop), worst[drop]] = False
    points[enough] = x
    worst_err = np.where(sub_valid & np.isfinite(err), err, -np.inf).max(axis=1)
    err_max[enough] = np.where(np.isfinite(worst_err), worst_err, np.inf)  # no finite error: unusable
    rays = cams.centres[views][None] - x[:, None]
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    cos = np.einsum("nvi,nwi->nvw", rays, rays)
    pair = sub_valid[:, :, None] & sub_valid[:, None, :]
    angle[enough] = np.degrees(np.arccos(np.clip(np.where(pair, cos, 1.0).min(axis=(1, 2)), -1.0, 1.0)))
    seen = np.zeros_like(valid)
    seen[enough] = sub_valid
    return points, err_max, seen, angle


def _sample_rgb(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    if len(uv) == 0:
        return np.zeros((0, 3), np.uint8)
    h, w = img.shape[:2]
    u = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    px = img[v, u]
    return (np.repeat(px[:, None], 3, axis=1) if px.ndim == 1 else px[:, ::-1]).astype(np.uint8)


def _concatenate(parts: list[DenseResult]) -> DenseResult:
    if not parts:
        return DenseResult.empty()
    return DenseResult(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("points_xyz", "points_rgb", "points_error_px", "n_views", "triangulation_angle_deg")),
                       dense_view_frames(parts))


def dense_view_frames(results: list[DenseResult]) -> np.ndarray:
    """The results' view_frames stacked in the order with_dense_points appends their points (-1 pads)."""
    parts = [r.view_frames for r in results if len(r)]
    if not parts:
        return np.zeros((0, 1), np.int64)
    width = max(v.shape[1] for v in parts)
    return np.concatenate([np.pad(v, ((0, 0), (0, width - v.shape[1])), constant_values=-1) for v in parts])
