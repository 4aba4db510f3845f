"""Preprocessing of a Recording into a ``capture.Sequence`` (``Recording.to_sequence``).

Per frame, in this order (each step is optional except the first two for RGB-D):
1. depth range: keep pixels with ``lo <= depth <= hi`` metres (RGB-D; for point clouds the
   range applies to the distance from the sensor, and only when asked for). By default for RGB-D
   the far end comes from the recording (``depth_range_from_data``): the 99.5th percentile of the
   valid depth of up to 5 frames spread over the recording, widened by 10 %, within a depth
   camera's plausible 10 m; the near end is the sensor's 0.1 m (a cloth lifted towards the camera
   is a small share of the pixels: a low percentile would cut it). So a tabletop camera keeps its
   table and a camera 2-4 m from the scene keeps its scene. ``depth_range=(lo, hi)`` fixes it;
2. back-projection of the valid pixels (each point keeps its source pixel);
3. ``workspace``: keep points inside a (min xyz, max xyz) box, camera metres;
4. ``voxel_size``: one REAL point per voxel, the one nearest the voxel's centroid, so that it
   keeps its true colour and a source pixel whose depth back-projects to it exactly;
5. ``remove_plane``: drop the inliers of the dominant plane (seeded NumPy RANSAC, deterministic);
6. ``remove_outliers``: Open3D statistical outlier removal;
7. ``max_points``: a seeded random subset (deterministic for a seed and frame).
Voxel down-sampling comes before the plane and outlier steps because those scale with the point
count and work as well on the thinned cloud. Frames left empty (all-zero depth, or nothing
passes the filters) are skipped with a warning that names the file, the step that removed every
point and the option that changes it; fewer than two frames left is a CaptureError that says so.
"""

from __future__ import annotations

import warnings

import numpy as np

from capture.geometry import backproject_depth
from capture.errors import CaptureError, IntrinsicsError

_AUTO = object()  # depth_range default: from the data for RGB-D, off for point clouds

SENSOR_DEPTH_RANGE = (0.1, 10.0)  # metres: what a depth camera plausibly measures
DATA_RANGE_FRAMES = 5  # frames sampled (evenly over the recording) for the depth range
DATA_RANGE_PERCENTILE = 99.5  # of the sampled valid depth: the far end
DATA_RANGE_MARGIN = 0.10  # the far end widened by this fraction of its depth (noise grows with depth)

# The step of ``Preprocessing`` that can leave a frame empty -> the options that change it.
STEP_OPTIONS = {
    "depth range": "--depth-range MIN MAX (depth_range=)",
    "workspace": "--workspace (workspace=)",
    "voxel": "--voxel (voxel_size=)",
    "plane removal": "--preset tabletop, which keeps the table plane that --preset auto removes from RGB-D input "
    "(remove_plane=False, or a smaller plane_distance=)",
    "outliers": "no --remove-outliers (remove_outliers=False)",
    "point cap": "max_points=",
}


def depth_range_from_data(
    depths, *, percentile=DATA_RANGE_PERCENTILE, margin=DATA_RANGE_MARGIN, sensor=SENSOR_DEPTH_RANGE, stride: int = 2
):
    """The depth range (lo, hi) metres of a recording from its depth images, and what it was
    measured on: {"percentile_m": p, "valid_m": [min, max], "frames": n, "pixels": k, ...}.

    depths: (H, W) float metres (0 or non-finite = no return), a few frames of the recording;
    every ``stride``-th pixel in each direction is used. lo is ``sensor``'s near end; hi the
    ``percentile`` of the valid depth widened by ``margin`` times itself, at most ``sensor``'s far
    end. No valid depth: ``sensor`` itself. Valid depth only outside ``sensor``: ``sensor`` too (it
    then removes every point, and the error says where the depth lies)."""
    vals = []
    for d in depths:
        v = np.asarray(d)[::stride, ::stride].ravel()
        vals.append(v[np.isfinite(v) & (v > 0)])
    v = np.concatenate(vals) if vals else np.zeros(0, np.float32)
    info = {"frames": len(vals), "pixels": int(len(v)), "percentile": percentile, "margin": margin}
    if len(v) == 0:
        return tuple(float(x) for x in sensor), info
    p_hi = float(np.percentile(v.astype(np.float64), percentile))
    info["percentile_m"] = round(p_hi, 4)
    info["valid_m"] = [round(float(v.min()), 4), round(float(v.max()), 4)]
    lo = float(sensor[0])
    hi = min(float(sensor[1]), p_hi * (1.0 + margin))
    if not lo < hi:
        return tuple(float(x) for x in sensor), info
    return (round(lo, 4), round(hi, 4)), info


def describe_depth_range(preprocessing: dict) -> str | None:
    """One phrase for a Sequence's meta["preprocessing"]: the depth range and where it came from."""
    r = (preprocessing or {}).get("depth_range")
    if r is None:
        return None
    how = preprocessing.get("depth_range_from")
    s = f"depth range {r[0]:.2f}-{r[1]:.2f} m"
    if how == "data":
        d = preprocessing.get("depth_range_data") or {}
        if "percentile_m" in d:
            s += (
                f" (from the data: the far end is percentile {d.get('percentile', DATA_RANGE_PERCENTILE):g} of "
                f"the valid depth in {d.get('frames')} frame(s), {d['percentile_m']:.2f} m, widened "
                f"{100 * d.get('margin', DATA_RANGE_MARGIN):.0f} %; --depth-range MIN MAX fixes it)"
            )
        else:
            s += " (the sensor's plausible range: no valid depth in the sampled frames)"
    elif how == "option":
        s += " (given)"
    return s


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
    if float(dims[0]) * float(dims[1]) * float(dims[2]) < 2.0**62:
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


PLANE_SAMPLE = 20000  # RANSAC runs on at most this many points: the plane is found as well, much faster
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
    counts = np.concatenate(
        [(np.abs(score @ nrm[k : k + 128].T + off[k : k + 128]) <= distance).sum(0) for k in range(0, len(nrm), 128)]
    )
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

    def __init__(
        self,
        source,
        is_rgbd,
        *,
        depth_range=_AUTO,
        workspace=None,
        remove_plane=False,
        plane_distance=0.01,
        remove_outliers=False,
        outlier_neighbors=20,
        outlier_std=2.0,
        voxel_size=0.005,
        max_points=None,
        seed=0,
        frames=None,
    ):
        bad = lambda msg: CaptureError(f"{source}: to_sequence: {msg}")
        self.depth_range_from = None  # "data" (chosen by choose_depth_range), "option", or None (off)
        self.depth_range_data = None  # what the data range was measured on
        if depth_range is _AUTO:
            self.depth_range_from = "data" if is_rgbd else None
            depth_range = SENSOR_DEPTH_RANGE if is_rgbd else None  # until choose_depth_range
        elif depth_range is not None:
            self.depth_range_from = "option"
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
                raise bad(
                    f"workspace must be ((xmin, ymin, zmin), (xmax, ymax, zmax)) metres with min < max, "
                    f"got {workspace!r}"
                )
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
        return {
            "depth_range": None if self.depth_range is None else list(self.depth_range),
            "depth_range_from": self.depth_range_from,
            "depth_range_data": self.depth_range_data,
            "workspace": None if self.workspace is None else self.workspace.tolist(),
            "remove_plane": self.remove_plane,
            "plane_distance": self.plane_distance,
            "remove_outliers": self.remove_outliers,
            "outlier_neighbors": self.outlier_neighbors,
            "outlier_std": self.outlier_std,
            "voxel_size": self.voxel_size,
            "max_points": self.max_points,
            "seed": self.seed,
            "frames": None if f is None else [f.start, f.stop, f.step],
        }

    def choose_depth_range(self, depths) -> None:
        """Under the default (``depth_range_from == "data"``): the range from these depth images
        (``depth_range_from_data``)."""
        if self.depth_range_from == "data":
            self.depth_range, self.depth_range_data = depth_range_from_data(depths)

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

    def filter(self, points, frame_index, steps=None) -> np.ndarray:
        """Indices into ``points`` (N, 3) metres of the points that survive steps 3-7 (ascending).

        steps: a list to append (step name, points left) to after each step that ran (names of
        ``STEP_OPTIONS``), so that an empty result can say which step emptied it."""
        note = steps.append if steps is not None else (lambda _: None)
        idx = np.arange(len(points))
        if self.workspace is not None:
            inside = np.all((points >= self.workspace[0]) & (points <= self.workspace[1]), axis=1)
            idx = idx[inside]
            note(("workspace", len(idx)))
        if self.voxel_size is not None:
            idx = idx[voxel_downsample_indices(points[idx], self.voxel_size)]
            note(("voxel", len(idx)))
        if self.remove_plane:
            idx = idx[~plane_inlier_mask(points[idx], self.plane_distance, self.seed)]
            note(("plane removal", len(idx)))
        if self.remove_outliers:
            idx = idx[outlier_keep_mask(points[idx], self.outlier_neighbors, self.outlier_std)]
            note(("outliers", len(idx)))
        idx = idx[cap_indices(len(idx), self.max_points, self.seed, frame_index)]
        note(("point cap", len(idx)))
        return idx

    def emptied_by(self, n_valid: int, n_in_range: int, steps, valid_range=None) -> str:
        """Why a frame has no points left: the step that removed every point, its setting, and the
        option that changes it (one phrase). n_valid: points with a return; n_in_range: after the
        depth range; steps: ``filter``'s (name, left) list; valid_range: (min, max) metres of the
        frame's valid depth (or distance), for the message."""
        if n_valid > 0 and n_in_range == 0:
            lo, hi = self.depth_range
            how = "from the data" if self.depth_range_from == "data" else "given"
            vr = None if valid_range is False else valid_range or (self.depth_range_data or {}).get("valid_m")
            where = f" (the depth lies at {vr[0]:.3g}-{vr[1]:.3g} m)" if vr is not None else ""
            scale = vr is not None and (vr[1] < SENSOR_DEPTH_RANGE[0] or vr[0] > SENSOR_DEPTH_RANGE[1])
            hint = (
                f", outside a depth camera's {SENSOR_DEPTH_RANGE[0]:g}-{SENSOR_DEPTH_RANGE[1]:g} m: is the depth "
                f"scale right? (--depth-scale, units per metre; depth_scale=)"
                if scale
                else ""
            )
            return (
                f"the depth range {lo:g}-{hi:g} m ({how}) removed every point{where}{hint}; change it with "
                f"{STEP_OPTIONS['depth range']}"
            )
        for name, left in steps:
            if left == 0:
                setting = {
                    "workspace": lambda: f" {None if self.workspace is None else self.workspace.tolist()}",
                    "plane removal": lambda: f" (plane_distance {self.plane_distance:g} m)",
                    "voxel": lambda: f" ({self.voxel_size:g} m)",
                }.get(name, lambda: "")()
                return f"the {name} step{setting} removed every point; change it with {STEP_OPTIONS[name]}"
        return "no point had a valid return"

    def range_mask_points(self, points) -> np.ndarray:
        """(N,) bool for point clouds: distance from the sensor within depth_range (all True when off)."""
        if self.depth_range is None:
            return np.ones(len(points), dtype=bool)
        r = np.linalg.norm(points.astype(np.float64), axis=1)
        return (r >= self.depth_range[0]) & (r <= self.depth_range[1])


def build_sequence(rec, **options):
    """``Recording`` -> ``capture.Sequence`` with points, colours, pixels, times, intrinsics, poses.

    Options are those of ``Preprocessing``, and ``appearance`` (None: on for RGB-D with a colour
    image in every frame; False: off; True or a ``capture.appearance.AppearanceOptions``:
    required): the appearance guide's guesses
    (capture/appearance.py) in ``Sequence.point_data`` and its summary in meta["appearance"].
    Sequence.meta gets {"fps", "depth_scale", "kind", "preprocessing", "frame_indices" (the
    recording frames kept), "start_time"}.
    """
    from capture.sequence import Sequence

    appearance = options.pop("appearance", None)  # the appearance guide (capture/appearance.py), see below
    try:
        pre = Preprocessing(rec.path, rec.is_rgbd, **options)
    except TypeError as e:  # an unknown option name
        raise TypeError(f"{rec.path}: to_sequence: {e}") from None
    if rec.is_rgbd and rec.intrinsics is None:
        raise IntrinsicsError(f"{rec.path}: no intrinsics: pass intrinsics= to capture.open to back-project")
    chosen = range(len(rec)) if pre.frames is None else range(len(rec))[pre.frames]
    if rec.is_rgbd and pre.depth_range_from == "data" and len(chosen):  # the depth range from the data
        sample = np.unique(np.linspace(0, len(chosen) - 1, min(DATA_RANGE_FRAMES, len(chosen))).round().astype(int))
        pre.choose_depth_range([rec[chosen[k]].depth for k in sample])
    points, colors, pixels, kept = [], [], [], []
    emptied = {}  # why frames were skipped -> [how many, their depth (min, max) or None, emptied_by's arguments]
    have_colors = True
    app = None  # the appearance guide's builder (RGB-D with colour, unless appearance=False)
    for i in chosen:
        fr = rec[i]
        src = rec.frame_source(i)
        if rec.is_rgbd:
            if not np.any(fr.depth > 0):
                warnings.warn(f"{src}: depth is all zero (no returns): frame {i} skipped", stacklevel=3)
                g = emptied.setdefault("the depth is all zero (no returns)", [0, None, None])
                g[0] += 1
                continue
            p, c, px = pre.rgbd_points(fr.depth, fr.color, rec.intrinsics.K)
            n_valid = int(np.count_nonzero(np.isfinite(fr.depth) & (fr.depth > 0)))
        else:
            keep = pre.range_mask_points(fr.points)
            p, c, px = fr.points[keep], None if fr.colors is None else fr.colors[keep], None
            n_valid = len(fr.points)
        steps = []
        idx = pre.filter(p, i, steps)
        if len(idx) == 0:
            vr = None
            if n_valid and not len(p):  # the depth range emptied it: where this frame's depth lies
                v = (
                    fr.depth[np.isfinite(fr.depth) & (fr.depth > 0)]
                    if rec.is_rgbd
                    else np.linalg.norm(fr.points.astype(np.float64), axis=1)
                )
                vr = (float(v.min()), float(v.max()))
            why = pre.emptied_by(n_valid, len(p), steps, vr)
            warnings.warn(f"{src}: no points left after preprocessing: {why}: frame {i} skipped", stacklevel=3)
            g = emptied.setdefault(pre.emptied_by(n_valid, len(p), steps, False), [0, None, (n_valid, len(p), steps)])
            g[0] += 1
            if vr is not None:  # the frames' depth, all of them
                g[1] = vr if g[1] is None else (min(g[1][0], vr[0]), max(g[1][1], vr[1]))
            continue
        points.append(np.ascontiguousarray(p[idx]))
        have_colors &= c is not None
        colors.append(None if c is None else np.ascontiguousarray(c[idx]))
        pixels.append(None if px is None else np.ascontiguousarray(px[idx]))
        kept.append(i)
        # ---- the appearance guide: colour optical flow lifted through the depth (capture/appearance.py)
        if app is None and appearance is not False and rec.is_rgbd and len(kept) == 1 and c is not None:
            from capture.appearance import AppearanceOptions, Builder

            app = Builder(rec.intrinsics.K, appearance if isinstance(appearance, AppearanceOptions) else None)
        if app is not None:
            if c is None:  # a frame without colour: no appearance guesses for this recording
                app = None
            else:
                from capture.appearance import to_gray
                from capture.geometry import valid_depth_mask

                dm = np.where(valid_depth_mask(fr.depth, None, pre.depth_range), fr.depth, 0.0)
                app.add(to_gray(fr.color), dm, px[idx], p[idx])
        # ---- end of the appearance guide
    if len(kept) < 2:
        whys = "; ".join(
            f"{n} frame(s): {w if args is None else pre.emptied_by(*args, vr)}" for w, (n, vr, args) in emptied.items()
        )
        raise CaptureError(
            f"{rec.path}: only {len(kept)} usable frame(s) of {len(chosen)} after "
            f"preprocessing; scene flow needs at least 2" + (f" ({whys})" if whys else "")
        )
    meta = {
        "fps": rec.fps,
        "depth_scale": rec.depth_scale,
        "kind": rec.kind,
        "preprocessing": pre.to_dict(),
        "frame_indices": kept,
        "start_time": rec.start_time,
    }
    if appearance and app is None and rec.is_rgbd:
        raise CaptureError(f"{rec.path}: to_sequence: appearance=True needs a colour image with every depth frame")
    point_data = {}
    if app is not None:  # the appearance guide's guesses ride with the points (capping, slicing, save)
        point_data = app.point_data()
        meta["appearance"] = app.summary()
    return Sequence(
        point_data=point_data,
        points=points,
        times=rec.times[kept],
        colors=colors if have_colors else None,
        pixels=pixels if rec.is_rgbd else None,
        intrinsics=None if rec.intrinsics is None else rec.intrinsics.K,
        image_size=None if rec.intrinsics is None else rec.intrinsics.image_size,
        poses=None if rec.poses is None else rec.poses[kept],
        source=rec.path,
        meta=meta,
    )
