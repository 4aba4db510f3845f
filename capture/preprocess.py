"""Preprocessing of a Recording into a ``capture.Sequence`` (``Recording.to_sequence``).

Per frame, in this order (each step is optional except the first two for RGB-D):
1. depth range: keep pixels with ``lo <= depth <= hi`` metres (RGB-D; for point clouds the
   range applies to the distance from the sensor, and only when asked for);
2. back-projection of the valid pixels (each point keeps its source pixel);
3. ``workspace``: keep points inside a (min xyz, max xyz) box, camera metres;
4. ``voxel_size``: one REAL point per voxel, the one nearest the voxel's centroid, so that it
   keeps its true colour and a source pixel whose depth back-projects to it exactly;
5. ``remove_plane``: drop the inliers of the dominant plane (seeded NumPy RANSAC, deterministic);
6. ``remove_outliers``: Open3D statistical outlier removal;
7. ``max_points``: a seeded random subset (deterministic for a seed and frame).
Voxel down-sampling comes before the plane and outlier steps because those scale with the point
count and work as well on the thinned cloud. Frames left empty (all-zero depth, or nothing
passes the filters) are skipped with a warning that names the file.
"""
from __future__ import annotations

import warnings

import numpy as np

from .geometry import backproject_depth
from .errors import CaptureError, IntrinsicsError

_AUTO = object()  # depth_range default: (0.1, 1.6) m for RGB-D, off for point clouds

DEFAULT_DEPTH_RANGE = (0.1, 1.6)  # metres: a tabletop depth camera's useful range


def voxel_downsample_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (M,) int64, ascending, of one point per occupied voxel: the one nearest the centroid.

    points: (N, 3) metres; voxel_size: metres. Ties go to the lowest index (deterministic).
    """
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    p = points.astype(np.float64)
    keys = np.floor(p / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0 ** 62:
        flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]  # one int64 per voxel
        order = np.argsort(flat, kind="stable")  # stable: within a voxel, ascending point index
        fs = flat[order]
        starts = np.flatnonzero(np.r_[True, fs[1:] != fs[:-1]])
    else:  # a huge extent: fall back to sorting the key rows
        order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
        ks = keys[order]
        starts = np.flatnonzero(np.r_[True, np.any(ks[1:] != ks[:-1], axis=1)])
    counts = np.diff(np.r_[starts, n])
    ps = p[order]
    cen = np.add.reduceat(ps, starts, axis=0) / counts[:, None]  # (M, 3) voxel centroids
    d2 = np.sum((ps - np.repeat(cen, counts, axis=0)) ** 2, axis=1)
    best = np.repeat(np.minimum.reduceat(d2, starts), counts)
    # The first (lowest-index) point of each voxel whose distance equals the voxel's minimum.
    pos = np.where(d2 == best, np.arange(n), n)
    return np.sort(order[np.minimum.reduceat(pos, starts)])


def cap_indices(n: int, max_points: int | None, seed: int, frame_index: int) -> np.ndarray:
    """Indices (min(n, max_points),) ascending: a random subset, fixed by (seed, frame_index)."""
    if max_points is None or n <= max_points:
        return np.arange(n)
    rng = np.random.default_rng([int(seed), int(frame_index)])
    return np.sort(rng.choice(n, size=int(max_points), replace=False))


PLANE_SAMPLE = 20000  # RANSAC runs on at most this many points: the plane is found as well, 10x faster
PLANE_SCORE = 4000  # and scores its candidate planes on at most this many of them


def plane_inlier_mask(points: np.ndarray, distance: float, seed: int, iterations: int = 1000) -> np.ndarray:
    """(N,) bool: points within ``distance`` metres of the dominant plane.

    RANSAC in NumPy, seeded: ``iterations`` planes through 3 random points of a seeded subset of at
    most PLANE_SAMPLE points, each scored by its inlier count on at most PLANE_SCORE of them (the
    first best wins ties), then refined by least squares on its inliers in the subset; inliers are
    every point within ``distance`` of the refined plane. The same points and seed always give the
    same mask: Open3D's ``segment_plane`` runs its iterations on parallel threads and, seeded or
    not, returned a different plane from run to run, which changed the fitted points and so made
    ``--resume`` refuse a killed fit (the input's digest differed).
    """
    n = len(points)
    if n < 3:
        return np.zeros(n, dtype=bool)
    p = points.astype(np.float64)
    rng = np.random.default_rng(int(seed))
    sub = p if n <= PLANE_SAMPLE else p[np.sort(rng.choice(n, PLANE_SAMPLE, replace=False))]
    score = sub if len(sub) <= PLANE_SCORE else sub[np.sort(rng.choice(len(sub), PLANE_SCORE, replace=False))]
    tri = sub[rng.integers(0, len(sub), size=(int(iterations), 3))]  # (I, 3 points, 3)
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(nrm, axis=1)
    ok = length > 1e-12
    if not ok.any():
        return np.zeros(n, dtype=bool)
    nrm, base = nrm[ok] / length[ok, None], tri[ok, 0]
    off = -np.einsum("ij,ij->i", nrm, base)
    counts = np.concatenate([(np.abs(score @ nrm[k:k + 128].T + off[k:k + 128]) <= distance).sum(0)
                             for k in range(0, len(nrm), 128)])
    best = int(np.argmax(counts))
    normal, d = nrm[best], off[best]
    inl = sub[np.abs(sub @ normal + d) <= distance]
    if len(inl) >= 3:  # least squares: the normal is the inliers' direction of least spread
        c = inl.mean(0)
        normal = np.linalg.svd(inl - c, full_matrices=False)[2][-1]
        d = -float(normal @ c)
    return np.abs(p @ normal + d) <= distance


def outlier_keep_mask(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """(N,) bool: points that Open3D's statistical outlier removal keeps."""
    import open3d as o3d
    if len(points) <= neighbors:
        return np.ones(len(points), dtype=bool)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    _, idx = pc.remove_statistical_outlier(nb_neighbors=int(neighbors), std_ratio=float(std_ratio))
    mask = np.zeros(len(points), dtype=bool)
    mask[np.asarray(idx, dtype=np.int64)] = True
    return mask


class Preprocessing:
    """The resolved, validated preprocessing options (see the module docstring)."""

    def __init__(self, source, is_rgbd, *, depth_range=_AUTO, workspace=None, remove_plane=False,
                 plane_distance=0.01, remove_outliers=False, outlier_neighbors=20, outlier_std=2.0,
                 voxel_size=0.005, max_points=None, seed=0, frames=None):
        bad = lambda msg: CaptureError(f"{source}: to_sequence: {msg}")
        if depth_range is _AUTO:
            depth_range = DEFAULT_DEPTH_RANGE if is_rgbd else None
        if depth_range is not None:
            try:
                lo, hi = (float(v) for v in depth_range)
            except (TypeError, ValueError):
                raise bad(f"depth_range must be (min, max) metres, got {depth_range!r}") from None
            if not (0 <= lo < hi):
                raise bad(f"depth_range must satisfy 0 <= min < max, got {depth_range!r}")
            depth_range = (lo, hi)
        if workspace is not None:
            ws = np.asarray(workspace, dtype=np.float64)
            if ws.shape != (2, 3) or not np.all(ws[0] < ws[1]):
                raise bad(f"workspace must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) metres with min < max, "
                          f"got {workspace!r}")
            workspace = ws
        if voxel_size is not None and not (float(voxel_size) > 0 and np.isfinite(float(voxel_size))):
            raise bad(f"voxel_size must be positive metres or None, got {voxel_size!r}")
        if max_points is not None and (not isinstance(max_points, (int, np.integer)) or max_points < 1):
            raise bad(f"max_points must be a positive integer or None, got {max_points!r}")
        if not (float(plane_distance) > 0):
            raise bad(f"plane_distance must be positive metres, got {plane_distance!r}")
        if frames is not None and not isinstance(frames, (slice, range)):
            raise bad(f"frames must be a slice (e.g. slice(0, 10)), got {frames!r}")
        self.depth_range = depth_range
        self.workspace = workspace
        self.remove_plane = bool(remove_plane)
        self.plane_distance = float(plane_distance)
        self.remove_outliers = bool(remove_outliers)
        self.outlier_neighbors = int(outlier_neighbors)
        self.outlier_std = float(outlier_std)
        self.voxel_size = None if voxel_size is None else float(voxel_size)
        self.max_points = None if max_points is None else int(max_points)
        self.seed = int(seed)
        self.frames = slice(frames.start, frames.stop, frames.step) if isinstance(frames, range) else frames

    def to_dict(self) -> dict:
        """JSON-able record of the options, for Sequence.meta."""
        f = self.frames
        return {"depth_range": None if self.depth_range is None else list(self.depth_range),
                "workspace": None if self.workspace is None else self.workspace.tolist(),
                "remove_plane": self.remove_plane, "plane_distance": self.plane_distance,
                "remove_outliers": self.remove_outliers, "outlier_neighbors": self.outlier_neighbors,
                "outlier_std": self.outlier_std, "voxel_size": self.voxel_size, "max_points": self.max_points,
                "seed": self.seed, "frames": None if f is None else [f.start, f.stop, f.step]}

    # ---- per-frame steps -------------------------------------------------------------------
    def rgbd_points(self, depth, color, K):
        """(H, W) depth metres, (H, W, 3) colour or None -> points (N,3) f32, colours (N,3) u8|None, pixels (N,2) i32."""
        mask = None
        if self.depth_range is not None:
            lo, hi = self.depth_range
            mask = (depth >= lo) & (depth <= hi)
        points, pixels = backproject_depth(depth, K, mask)
        colors = None if color is None else color[pixels[:, 0], pixels[:, 1]]
        return points, colors, pixels

    def filter(self, points, frame_index) -> np.ndarray:
        """Indices into ``points`` (N, 3) metres of the points that survive steps 3-7 (ascending)."""
        idx = np.arange(len(points))
        if self.workspace is not None:
            inside = np.all((points >= self.workspace[0]) & (points <= self.workspace[1]), axis=1)
            idx = idx[inside]
        if self.voxel_size is not None:
            idx = idx[voxel_downsample_indices(points[idx], self.voxel_size)]
        if self.remove_plane:
            idx = idx[~plane_inlier_mask(points[idx], self.plane_distance, self.seed)]
        if self.remove_outliers:
            idx = idx[outlier_keep_mask(points[idx], self.outlier_neighbors, self.outlier_std)]
        return idx[cap_indices(len(idx), self.max_points, self.seed, frame_index)]

    def range_mask_points(self, points) -> np.ndarray:
        """(N,) bool for point clouds: distance from the sensor within depth_range (all True when off)."""
        if self.depth_range is None:
            return np.ones(len(points), dtype=bool)
        r = np.linalg.norm(points.astype(np.float64), axis=1)
        return (r >= self.depth_range[0]) & (r <= self.depth_range[1])


def build_sequence(rec, **options):
    """``Recording`` -> ``capture.Sequence`` with points, colours, pixels, times, intrinsics, poses.

    Options are those of ``Preprocessing``, and ``appearance`` (None: on for RGB-D with a colour
    image in every frame; False: off; True: required): the appearance guide's guesses
    (capture/appearance.py) in ``Sequence.point_data`` and its summary in meta["appearance"].
    Sequence.meta gets {"fps", "depth_scale", "kind", "preprocessing", "frame_indices" (the
    recording frames kept), "start_time"}.
    """
    from .sequence import Sequence

    appearance = options.pop("appearance", None)  # the appearance guide (capture/appearance.py), see below
    try:
        pre = Preprocessing(rec.path, rec.is_rgbd, **options)
    except TypeError as e:  # an unknown option name
        raise TypeError(f"{rec.path}: to_sequence: {e}") from None
    if rec.is_rgbd and rec.intrinsics is None:
        raise IntrinsicsError(f"{rec.path}: no intrinsics: pass intrinsics= to capture.open to back-project")
    chosen = range(len(rec)) if pre.frames is None else range(len(rec))[pre.frames]
    points, colors, pixels, kept = [], [], [], []
    have_colors = True
    app = None  # the appearance guide's builder (RGB-D with colour, unless appearance=False)
    for i in chosen:
        fr = rec[i]
        src = rec.frame_source(i)
        if rec.is_rgbd:
            if not np.any(fr.depth > 0):
                warnings.warn(f"{src}: depth is all zero (no returns): frame {i} skipped", stacklevel=3)
                continue
            p, c, px = pre.rgbd_points(fr.depth, fr.color, rec.intrinsics.K)
        else:
            keep = pre.range_mask_points(fr.points)
            p, c, px = fr.points[keep], None if fr.colors is None else fr.colors[keep], None
        idx = pre.filter(p, i)
        if len(idx) == 0:
            warnings.warn(f"{src}: no points left after preprocessing "
                          f"(depth_range={pre.depth_range}, workspace="
                          f"{None if pre.workspace is None else pre.workspace.tolist()}): frame {i} skipped",
                          stacklevel=3)
            continue
        points.append(np.ascontiguousarray(p[idx]))
        have_colors &= c is not None
        colors.append(None if c is None else np.ascontiguousarray(c[idx]))
        pixels.append(None if px is None else np.ascontiguousarray(px[idx]))
        kept.append(i)
        # ---- the appearance guide: colour optical flow lifted through the depth (capture/appearance.py)
        if app is None and appearance is not False and rec.is_rgbd and len(kept) == 1 and c is not None:
            from .appearance import Builder
            app = Builder(rec.intrinsics.K)
        if app is not None:
            if c is None:  # a frame without colour: no appearance guesses for this recording
                app = None
            else:
                from .appearance import to_gray
                from .geometry import valid_depth_mask
                dm = np.where(valid_depth_mask(fr.depth, None, pre.depth_range), fr.depth, 0.0)
                app.add(to_gray(fr.color), dm, px[idx], p[idx])
        # ---- end of the appearance guide
    if len(kept) < 2:
        raise CaptureError(f"{rec.path}: only {len(kept)} usable frame(s) of {len(chosen)} after "
                           f"preprocessing; scene flow needs at least 2")
    meta = {"fps": rec.fps, "depth_scale": rec.depth_scale, "kind": rec.kind,
            "preprocessing": pre.to_dict(), "frame_indices": kept, "start_time": rec.start_time}
    if appearance and app is None and rec.is_rgbd:
        raise CaptureError(f"{rec.path}: to_sequence: appearance=True needs a colour image with every depth frame")
    point_data = {}
    if app is not None:  # the appearance guide's guesses ride with the points (capping, slicing, save)
        point_data = app.point_data()
        meta["appearance"] = app.summary()
    return Sequence(point_data=point_data, points=points, times=rec.times[kept], colors=colors if have_colors else None,
                    pixels=pixels if rec.is_rgbd else None,
                    intrinsics=None if rec.intrinsics is None else rec.intrinsics.K,
                    image_size=None if rec.intrinsics is None else rec.intrinsics.image_size,
                    poses=None if rec.poses is None else rec.poses[kept], source=rec.path, meta=meta)
