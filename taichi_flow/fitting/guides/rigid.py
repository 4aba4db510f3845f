"""A first guess of the flow from rigid clusters: the target of the fit's guide term.

The truncated Chamfer only pulls a point towards next-frame points within its truncation radius
(docs/objective.md §2.4); a mover faster than that (a vehicle at 12 m/s, a garment swung 25 cm,
a pebble thrown across the table) gets no pull, or a pull towards whatever is near it. A rigid
registration of each object does not have that limit. So before fitting, each frame pair gets a
guess (after ICP-Flow, Lin & Caesar, CVPR 2024):

1. each frame (or, with ``joint``, each frame pair's two frames together, as ICP-Flow does) is
   over-segmented by DBSCAN (Open3D's ``cluster_dbscan``, ``clusters.dbscan_labels``). The radius
   (``options_for``): on LiDAR the k-distance rule (``dbscan_radius``: 95% of the points are core
   points; ICP-Flow uses a fixed 0.25 m), elsewhere 2.5 x the median
   spacing (even RGB-D sampling, whose k-distance tail is fattened by flying pixels and holes);
   on LiDAR (``eps_grow``) the radius also grows where the points thin out (a LiDAR's rings
   spread with range: a car 25-30 m away is sampled 3x sparser than the frame's median and a
   fixed radius cuts it into dozens of fragments; ``_frame_labels``); clusters under
   ``min_cluster`` points are not registered (LiDAR: 20, ICP-Flow's min_cluster_size; a smaller
   one matches clutter anywhere);
2. each cluster c of the source frame is registered rigidly to the other frame's points by
   point-to-point ICP (Open3D's ``registration_icp``) from several starting translations: none;
   the modes of the histogram of pairwise displacements between the cluster's points and the
   other frame's within ``max_motion`` (``histogram_starts``, ICP-Flow's initial translation);
   and the centroid shifts to the other frame's clusters of similar size within ``max_motion``.
   A registration's score (``_score``) is the lesser of the fraction of the cluster's points
   with a partner within ``corr`` (on LiDAR, ``local_corr``: at least twice the cluster's own
   spacing, ``_local``, as a sparse cluster's fresh samples in the other sweep lie farther
   apart than the frame's corr) and the fraction of the other frame's points in the moved
   cluster's box with a partner in it; of the runs within ``margin`` of the best score, the one
   that moves the cluster least wins (the identity's run when it is as good: static first; a
   car matched onto the car beside it in the next lane scores about as well as the
   true motion and moves farther). When the identity's run already scores 1 - margin, no other
   start is tried (none could win);
3. a cluster whose shape fixes no rotation (``rotation_information``: a sphere, a cap of one)
   moves by translation only (ICP's rotation of a ball is whatever the sampling makes it);
4. the guess for the cluster's points is R p + t - p; a guess whose largest displacement is under
   ``snap`` is exactly zero (a static object's registration wanders by a fraction of the sampling
   spacing), and a cluster scored under ``min_fitness`` gets no guess (weight 0: an object that
   leaves the view, a deformation rigid ICP cannot follow). Points DBSCAN calls noise get no
   guess. With ``still`` (LiDAR: ``STILL``), a chosen motion whose mean displacement is within
   ``still_reach`` (corr) and under which the cluster's mean nearest-neighbour distance to the
   other frame is not below the unmoved cluster's / (1 + still) is a still object's wander (ICP
   slides a resampled wall along itself by a few cm): exactly zero, a static decision with a
   margin. With ``split``, the points a cluster's motion leaves without a partner are clustered
   and registered again (an object touching another: the pebble next to the box); such a part's
   guess is taken only when it scores 1 - margin. With ``plane`` (off), the chosen motion of a
   shape that fixes its rotation is refined by point-to-plane ICP and kept when it scores within
   ``margin``: it helps rigid vehicles and boxes but follows deforming cloth and garments much
   worse, so it is not on;
5. with ``relay``, every pair is registered again, last pair first, with the other
   registrations' guesses as priors (``_register_pair``'s ``priors``): the backward registration
   t+1 -> t with the forward guesses of t+1 (towards t+2) reversed (constant velocity) and the
   forward guesses of t carried back (``_carried``: inverted at the points they land on); then the
   forward one t -> t+1 with the new backward guesses carried back and the backward guesses of t
   reversed. A prior's translation over a cluster is one more ICP start; a split part takes a run
   that agrees with a prior over the least-moving one (of those within ``margin`` of the best
   score), and is accepted from ``min_fitness`` when its motion agrees with a prior and explains
   its points by ``margin`` better than its parent's motion. So a motion found where an object
   stands apart (the pebble clear of the box, its own DBSCAN cluster) is relayed to the frames
   where it is merged, and a split part whose other direction first went wrong (the clear
   pebble's backward registration into the frame where it touches the box) is confirmed instead
   of dropped by the next step. A prior agrees with a motion within ``_reach`` (``corr``, or half
   the prior's length: a constant-velocity prior of a fast mover on a curve is off by its change
   of velocity). With ``relay_split``, the points of a cluster whose prior from this pass
   (``_trusted``: carried from a clean registration, a confirmed or a relayed part) disagrees with
   the cluster's motion, at most that fraction of it, are split off too although that motion
   leaves them partners (a pebble merged with the box it passes, laid onto the box by the box's
   motion); such a part takes the best-scored run that reaches the prior and not its parent's
   motion, when it scores ``min_fitness`` and matches 1 - ``margin`` of its points
   (``_relayed``): whatever its motion, a small object beside a big one scores low against the
   big one's surface, so the pairs where it stands apart carry its motion back along the
   sequence. A cluster registered again keeps its first histogram starts (``hist_cache``): it
   differs from its first registration only by its priors;
6. with ``cycle``, a cluster's guess that the other direction's guesses do not carry back
   (``_inconsistent``, forward-backward consistency) is dropped (weight 0): a cluster mostly lost
   to holes, laid by ICP onto another object.
7. with ``keep`` (> 1; the tabletop preset, ``KEEP``), a guess the field cannot hold by the data
   alone is marked to be kept (``keep_factors``): a trusted registration (``_trusted``) of a
   cluster of at most ``keep_share`` of the frame's points that moves farther than ``corr`` and
   than ``keep_ratio`` x its own extent (a 2 cm pebble thrown 3 cm a frame), and that a
   neighbouring pair's guesses confirm (constant velocity; two frames have none). Such an object's unmoved points have no partner of its own in the other
   frame, only whatever it passes (the Chamfer's nearest neighbours belong to something else), and
   its few points weigh little against the field's smoothness, so the fit lays it back onto its
   neighbours. Its points get the factor ``keep`` on the fit's pull, the points within twice its
   motion of it whose guess is a trusted registration of a bigger cluster ``keep_near`` (the box
   it passes, held at its own guesses where the kept pull would drag it along): ``Guide.kf`` /
   ``kb``, 1 elsewhere; a deforming surface, slow against its size, keeps 1.

Both directions are guessed (t -> t+1 for the forward flows, t+1 -> t for the reverse ones), as
the objective fits both. The fit (``FitConfig.guide = "rigid"``, docs/objective.md §13) first
regresses the field onto the guesses (``engine/warm_start.py``), then keeps them as one term of
its cost (``ObjectiveConfig.guide_weight``, a pull beside the Chamfer terms).

Coordinates: model units throughout (the fitted frames), so every length parameter is model
units. NumPy, scipy and Open3D only (no Taichi). Figures: benchmarks/guide_check.py.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GuideOptions:
    """Lengths in model units."""

    eps: float  # DBSCAN radius
    min_points: int  # DBSCAN core neighbourhood, also the least cluster size registered (see min_cluster)
    max_motion: float  # the farthest a cluster is looked for in the other frame
    corr: float  # ICP correspondence distance, and the fitness radius
    snap: float  # a guess moving no point farther than this is zero
    min_fitness: float = 0.5  # least fraction of a cluster's points matched after ICP
    margin: float = 0.1  # how much more of the cluster a run must match to beat one that moves it less
    max_starts: int = 6  # centroid-shift translations tried (besides none and the histogram's)
    max_iteration: int = 30  # ICP iterations per start
    hist_peaks: int = 3  # modes of the displacement histogram tried as starts (0: none)
    hist_bin: float = 0.0  # the histogram's bin edge (model units); 0: corr
    hist_points: int = 64  # the cluster's points that vote (a seeded subsample)
    hist_targets: int = 2048  # the other frame's candidate points voted for (a seeded subsample)
    max_vertical: float = 0.0  # > 0: a histogram start moves at most this along z (LiDAR: z up)
    joint: bool = False  # cluster each frame pair's two frames together (ICP-Flow) instead of each frame
    min_cluster: int = 0  # least cluster size registered (0: min_points; ICP-Flow: 20 on LiDAR)
    symmetric: bool = True  # score a registration by both directions' match fractions (the lesser)
    degenerate: float = 0.05  # rotation information (relative) under which, about every axis, a shape only translates
    cycle: bool = True  # drop a cluster's guess that the other direction's guesses do not undo
    split: bool = True  # register again the points a cluster's motion leaves unmatched, when they cluster
    relay: bool = True  # register every pair again with the other registrations' guesses as priors
    # in the relay, the largest fraction of a cluster that is split off and registered again where
    # the priors disagree with the cluster's motion (a small object merged with a big one; 0: never)
    relay_split: float = 0.1
    # the least score of a cluster's registration whose guesses may split another's (``_trusted``)
    relay_trust: float = 0.7
    plane: bool = False  # refine the chosen motion by point-to-plane ICP (off: an ablation, see the module's notes)
    # > 0: the static decision (``_still``): a chosen motion whose mean displacement is at most
    # ``still_reach`` and under which the cluster's mean nearest-neighbour distance in the other
    # frame is not below the unmoved cluster's / (1 + still) is a wander of ICP on a still object
    # (sliding along its own resampled surface): exactly zero
    still: float = 0.0
    still_reach: float = 0.0  # model units; 0: corr
    # > 0: DBSCAN's radius grows where the sampling thins out (``_frame_labels``: up to
    # ``eps_grow`` x the local k-distance, at most 3 x eps; LiDAR rings spread with range)
    eps_grow: float = 0.0
    # > 0: a cluster's ``corr`` is at least this x its own median spacing (``_local``: a car 30 m
    # from a LiDAR is sampled 3x sparser than the frame's median, and a fixed corr matches under
    # half of it whatever its motion)
    local_corr: float = 0.0
    # > 1: the factor of the fit's pull on the guesses of a trusted cluster moving farther than
    # corr and keep_ratio x its extent (``keep_factors``)
    keep: float = 0.0
    keep_ratio: float = 0.5
    keep_near: float = 10.0  # the factor at the guessed points near such a cluster (``keep_factors``)
    keep_share: float = 0.01  # the largest share of its frame's points such a cluster has
    seed: int = 0

    def __post_init__(self):
        for name in ("eps", "max_motion", "corr", "snap"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"guide option {name} must be a finite length > 0 (model units), got {v!r}")
        for name in ("hist_bin", "max_vertical", "still_reach", "eps_grow", "local_corr"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"guide option {name} must be a finite length >= 0 (model units), got {v!r}")
        for name in ("keep", "keep_ratio", "keep_near", "keep_share"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"guide option {name} must be a finite number >= 0, got {v!r}")
        if not (isinstance(self.min_points, (int, np.integer)) and self.min_points >= 3):
            raise ValueError(f"guide option min_points must be an integer >= 3, got {self.min_points!r}")
        for name, lo in (
            ("max_starts", 0),
            ("max_iteration", 1),
            ("hist_peaks", 0),
            ("hist_points", 1),
            ("hist_targets", 1),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"guide option {name} must be an integer >= {lo}, got {v!r}")
        for name in ("min_fitness", "margin", "degenerate", "still", "relay_split", "relay_trust"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ValueError(f"guide option {name} must be a fraction in [0, 1], got {v!r}")


@dataclass
class Guide:
    """Per fitted frame t: ``forward[t]`` (N_t, 3) the guessed flow towards t+1 (zeros for the last
    frame), ``backward[t]`` (N_t, 3) towards t-1 (zeros for the first), ``wf[t]`` / ``wb[t]`` (N_t,)
    float 0/1: whether a point has a guess. ``clusters``: one dict per registered cluster and
    direction (frame, direction, points, fitness, moved, start) for reports. ``kf`` / ``kb``:
    per frame (N_t,) the factor of the fit's pull towards each guess (``keep_factors``), or None
    (1 everywhere)."""

    forward: list
    backward: list
    wf: list
    wb: list
    clusters: list
    kf: list | None = None
    kb: list | None = None

    def coverage(self) -> float:
        """Fraction of the points (both directions) with a guess."""
        n = sum(len(w) for w in self.wf) + sum(len(w) for w in self.wb)
        return float((sum(w.sum() for w in self.wf) + sum(w.sum() for w in self.wb)) / max(n, 1))

    def moving_fraction(self) -> float:
        """Fraction of the guessed points whose guess is not zero."""
        g = [np.linalg.norm(f, axis=1)[w > 0] for f, w in zip(self.forward + self.backward, self.wf + self.wb)]
        g = np.concatenate(g) if g else np.zeros(0)
        return float((g > 0).mean()) if len(g) else 0.0


def _pcd(p):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(p, dtype=np.float64)))


def _bounds(p):
    """The least and the greatest coordinates (3,) of points p (n, 3), n >= 1: ``p.min(0)``,
    ``p.max(0)`` column by column (NumPy reduces the first axis of a narrow array many times
    slower than a column)."""
    return (
        np.array([p[:, 0].min(), p[:, 1].min(), p[:, 2].min()]),
        np.array([p[:, 0].max(), p[:, 1].max(), p[:, 2].max()]),
    )


def _fitness(tree, p, corr):
    d = tree.query(p, distance_upper_bound=corr)[0]
    return float(np.isfinite(d).mean()) if len(p) else 0.0


class _Near:
    """The other frame's points near a cluster: ``Q`` (n, 3) in the frame's order, and ``xo``, the
    order that sorts them along x (``box``: the points in a box by two binary searches along x,
    then its y and z bounds)."""

    def __init__(self, Q, xo):
        self.Q, self.xo, self.xs = Q, xo, Q[xo, 0]

    def box(self, lo, hi, ordered: bool = True):
        """The indices of the points in the box [lo, hi] (bounds included): in the frame's order,
        or with ``ordered`` False in x order."""
        j = self.xo[np.searchsorted(self.xs, lo[0], "left") : np.searchsorted(self.xs, hi[0], "right")]
        q = self.Q[j]
        j = j[(q[:, 1] >= lo[1]) & (q[:, 1] <= hi[1]) & (q[:, 2] >= lo[2]) & (q[:, 2] <= hi[2])]
        return np.sort(j) if ordered else j


def _score(tree_d, moved, Q: _Near, o: GuideOptions):
    """How well the moved cluster matches the other frame: the fraction of its points with a
    partner within ``corr``; with ``symmetric``, the lesser of that and the fraction of the other
    frame's points near the cluster (``Q``) in the moved cluster's box (grown by ``corr``) with a
    partner in the moved cluster (a cluster laid onto a larger or denser structure matches itself,
    not the structure)."""
    return _score_hits(tree_d, moved, Q, o)[0]


def _score_hits(tree_d, moved, Q: _Near, o: GuideOptions):
    """``_score`` and which of the moved points have a partner within ``corr`` (n,) bool."""
    from scipy.spatial import cKDTree

    hit = np.isfinite(tree_d.query(moved, distance_upper_bound=o.corr)[0])
    a = float(hit.mean()) if len(moved) else 0.0
    if not o.symmetric:
        return a, hit
    lo, hi = _bounds(moved)
    q = Q.Q[Q.box(lo - o.corr, hi + o.corr, ordered=False)]
    if len(q) == 0:
        return 0.0, hit
    return min(a, _fitness(cKDTree(moved), q, o.corr)), hit


def _still(tree_d, P, moved, o: GuideOptions) -> float:
    """The unmoved cluster's mean nearest-neighbour distance in the other frame over the moved
    one's (each distance capped at 2 x corr): about 1 for a still object, whose registration only
    slides it along its own resampled surface, and well above 1 for a mover."""
    cap = 2.0 * o.corr
    d0 = np.minimum(tree_d.query(P, distance_upper_bound=cap)[0], cap).mean()
    d1 = np.minimum(tree_d.query(moved, distance_upper_bound=cap)[0], cap).mean()
    return float(d0 / max(d1, 1e-12))


def _kabsch(P, Q):
    """The rotation R and translation t minimising |R P + t - Q| (paired rows)."""
    pc, qc = P.mean(0), Q.mean(0)
    U, _, Vt = np.linalg.svd((P - pc).T @ (Q - qc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, qc - R @ pc


def rotation_information(points, normals):
    """The information about a rigid rotation of a surface (points (n, 3), unit normals) that
    a point-to-plane fit has once the translation is free (Zhang, Kaess, Singh, ICRA 2016,
    degeneracy of optimisation-based estimation): eigenvalues (3,) and eigenvectors (3, 3) of
    the rotation block's Schur complement of J^T J / n, J's rows [(q x n) / r, n] with q the
    points about their centroid and r their RMS radius (a rotation by w moves points by about
    |w| r), relative to the largest eigenvalue of the translation block. A sphere (normals
    through its centre) has none about any axis, a cylinder none about its own axis."""
    q = points - points.mean(0)
    r = max(float(np.sqrt((q**2).sum(1).mean())), 1e-12)
    J = np.concatenate([np.cross(q, normals) / r, normals], 1)
    H = J.T @ J / len(J)
    Htt = H[3:, 3:]
    S = H[:3, :3] - H[:3, 3:] @ np.linalg.pinv(Htt) @ H[3:, :3]
    lam, V = np.linalg.eigh(S)
    return lam / max(float(np.linalg.eigvalsh(Htt).max()), 1e-30), V


def _drop_degenerate_rotation(P, moved, tree_d, dst, o: GuideOptions):
    """The registration P -> moved as a pure translation when the cluster's shape fixes no
    rotation (``rotation_information`` under ``degenerate`` about every axis: a sphere or a cap
    of one, whose ICP rotation is whatever the sampling makes it): the translation refitted by
    translation-only ICP from the registration's centroid shift. None when some axis is fixed
    (a rotation partly fixed is kept whole: the shape's outline, which point-to-point ICP uses and
    the normals do not see, may fix the rest)."""
    import open3d as o3d

    R, _ = _kabsch(P, moved)
    pc = _pcd(P)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
    lam, _ = rotation_information(P @ R.T, np.asarray(pc.normals) @ R.T)
    if lam.max() >= o.degenerate:
        return None
    tt = _translation_icp(P, tree_d, dst, moved.mean(0) - P.mean(0), o)
    return P + tt


def _translation_icp(P, tree_d, dst, t0, o: GuideOptions, iters: int = 30):
    """Translation-only ICP of P into the other frame from t0: t += mean offset to the nearest
    points within ``corr`` (the least-squares translation of the matched pairs)."""
    t = np.asarray(t0, np.float64).copy()
    for _ in range(iters):
        d, j = tree_d.query(P + t, distance_upper_bound=o.corr)
        ok = np.isfinite(d)
        if not ok.any():
            break
        step = (dst[j[ok]] - (P[ok] + t)).mean(0)
        t += step
        if np.linalg.norm(step) < 1e-3 * o.corr:
            break
    return t


def _subsample(p, n, rng):
    return p if len(p) <= n else p[rng.choice(len(p), n, replace=False)]


def histogram_starts(P, Q, o: GuideOptions, rng) -> list:
    """Translations of cluster P (n, 3) towards candidate points Q (m, 3): the modes of the
    histogram of the pairwise displacements q - p within ``max_motion`` (and ``max_vertical``
    along z when set), bins of ``hist_bin`` (default ``corr``). A translation that carries much of
    P onto Q makes many pairs agree (ICP-Flow's initial translation, CVPR 2024). Each bin's votes
    are summed over its 3x3x3 neighbourhood (a mode split between bins still wins); peaks are
    taken greedily, none within 3 bins of a stronger one; a peak's translation is the mean
    displacement in its bin. Up to ``hist_peaks``, strongest first; P and Q are seeded
    subsamples of ``hist_points`` and ``hist_targets``."""
    if o.hist_peaks <= 0 or len(P) == 0 or len(Q) == 0:
        return []
    P = _subsample(P, o.hist_points, rng)
    Q = _subsample(Q, o.hist_targets, rng)
    d = (Q[None, :, :] - P[:, None, :]).reshape(-1, 3)
    keep = np.einsum("ij,ij->i", d, d) <= o.max_motion**2
    if o.max_vertical > 0:
        keep &= np.abs(d[:, 2]) <= o.max_vertical
    d = d[keep]
    if len(d) == 0:
        return []
    b = o.hist_bin if o.hist_bin > 0 else o.corr
    lin, occ, ku, votes = _box_votes(np.floor(d / b).astype(np.int64))
    order = np.argsort(-votes, kind="stable")
    free = np.ones(len(occ), bool)  # the bins not within 3 of a peak taken
    out, at = [], 0
    while len(out) < o.hist_peaks:
        rest = np.flatnonzero(free[order[at:]])
        if len(rest) == 0:
            break
        at += int(rest[0])
        i = order[at]
        c = ku[i]
        free &= (np.abs(ku[:, 0] - c[0]) > 3) | (np.abs(ku[:, 1] - c[1]) > 3) | (np.abs(ku[:, 2] - c[2]) > 3)
        out.append(d[lin == occ[i]].mean(0))
    return out


# the most cells of the dense box of displacement bins (_box_votes) before the sparse sums instead
DENSE_BINS = 4_000_000


def _box_votes(k):
    """The occupied bins of the integer bin coordinates k (n, 3), in lexicographic order: each row's
    bin's linear id (n,), the occupied bins' ids (B,) and coordinates (B, 3), and their votes
    summed over each one's 3x3x3 neighbourhood (B,). A dense histogram over the rows' bounding box, read
    at each occupied bin's 27 neighbours; where that box has more than ``DENSE_BINS`` cells, the
    same sums over the sorted occupied bins (27 binary searches)."""
    lo, hi = _bounds(k)
    lo = lo - 1
    dims = hi + 2 - lo
    kk = k - lo
    lin = (kk[:, 0] * dims[1] + kk[:, 1]) * dims[2] + kk[:, 2]
    cells = int(np.prod(dims))
    if cells <= DENSE_BINS:
        H = np.bincount(lin, minlength=cells)
        occ = np.flatnonzero(H)
        votes = np.zeros(len(occ), np.int64)
        for s in (-dims[1] * dims[2], 0, dims[1] * dims[2]):  # the box is one cell wider: no read wraps
            for r in (-dims[2], 0, dims[2]):
                at = occ + (s + r)
                votes += H[at - 1] + H[at] + H[at + 1]
        return lin, occ, np.stack(np.unravel_index(occ, tuple(dims)), 1) + lo, votes
    u, cnt = np.unique(lin, return_counts=True)
    off = np.array([(i * dims[1] + j) * dims[2] + m for i in (-1, 0, 1) for j in (-1, 0, 1) for m in (-1, 0, 1)])
    votes = np.zeros(len(u), np.int64)
    for s in off:  # the bounding box is one cell wider than the rows' bins: no offset wraps a row
        q = u + s
        pos = np.minimum(np.searchsorted(u, q), len(u) - 1)
        hit = u[pos] == q
        votes[hit] += cnt[pos[hit]]
    return lin, u, np.stack(np.unravel_index(u, tuple(dims)), 1) + lo, votes


def _prior_translation(idx, priors):
    """The priors' translations for the points idx: per prior (flow (N_s, 3), weight (N_s,)), the
    median of its flows over the points that have one, when at least half of them do."""
    out = []
    for F, W in priors:
        m = W[idx] > 0
        if m.sum() >= 0.5 * len(idx):
            out.append(np.median(F[idx][m], axis=0))
    return out


def _register_pair(
    src,
    dst,
    lab_s,
    lab_d,
    tree_d,
    o: GuideOptions,
    frame: int,
    direction: int,
    rng,
    priors=(),
    hist_cache=None,
    split_priors=(),
):
    """Flow guesses (N_s, 3) and weights (N_s,) of src's clusters registered into dst.

    ``hist_cache``: a dict of each cluster's histogram starts by (frame, direction, label),
    filled when a cluster is first registered and read when it is registered again (the relay):
    a cluster registered twice gets the same starts (the histogram's seeded subsample is not
    drawn again), and differs only by its priors. With ``relay``, it also keeps each ICP run and
    refinement by its exact inputs (``_PairRegistration._icp``, ``_refine``): the relay repeats
    every run but those from its priors, and those give the same results again; and each first-pass
    cluster's near points (``_near_cached``), which the relay reads once.

    ``priors``: (flow (N_s, 3), weight (N_s,)) guesses of src's points from other registrations
    (the other direction's carried back, the neighbouring pair's reversed; see ``rigid_guide``).
    A prior's translation over a cluster or split part (``_prior_translation``) is one more start.
    For a split part, a run that agrees with a prior (``_agrees``) wins over the least-moving one
    among those within ``margin`` of the best score, and the part is taken from ``min_fitness``
    (not 1 - margin) when its motion agrees with a prior and explains its points by ``margin``
    better than its parent's motion does: another registration found the same motion, and the
    part's points are better off with it.

    The clusters are registered in label order (``_PairRegistration.register``: the starts, the
    ICP runs from them, the choice among the runs, its refinements), then the split parts of the
    clusters whose guess was taken, each after all clusters."""
    from taichi_flow.engine.clusters import dbscan_labels

    pair = _PairRegistration(src, dst, lab_d, tree_d, o, frame, direction, rng, priors, hist_cache, split_priors)
    flow = np.zeros_like(src, dtype=np.float64)
    w = np.zeros(len(src), np.float32)
    group = np.full(len(src), -1, np.int64)  # the report entry whose guess a point has
    report = []
    Cs = int(lab_s.max()) + 1 if len(lab_s) else 0
    order = np.argsort(lab_s, kind="stable")
    bounds = np.searchsorted(lab_s[order], np.arange(-1, Cs + 1))
    least = max(o.min_points, o.min_cluster)
    # (points, label, depth: 0 a cluster, 1 a split part, the parent's guess at a part's points,
    # whether the part is one that a prior disagreed with the parent over)
    queue = [(order[bounds[c + 1] : bounds[c + 2]], c, 0, None, False) for c in range(Cs)]
    while queue:
        idx, c, depth, pdisp, odd = queue.pop(0)
        if len(idx) < least:
            continue
        rep, disp, moved, taken = pair.register(idx, c, depth, pdisp, odd)
        report.append(rep)
        if not taken:
            continue
        flow[idx] = disp
        w[idx] = 1.0
        group[idx] = len(report) - 1
        if depth == 0 and o.split:
            # the points this motion leaves without a partner: when they make a cluster of
            # their own (an object touching another: a pebble thrown past a box), register
            # that too; its guess replaces the parent's where it is accepted
            lost = idx[~pair.partnered(moved, rep.get("corr", o.corr))]
            if len(lost) >= least:
                sub = dbscan_labels(src[lost], o.eps, o.min_points)
                for k in range(int(sub.max()) + 1):
                    part = lost[sub == k]
                    queue.append((part, f"{c}.{k}", 1, flow[part].copy(), False))
            # the points whose prior (another registration's guess) disagrees with this motion
            # though it leaves them a partner (a pebble touching the box it passes, laid on the
            # box by the box's motion): when they make a cluster of their own, register that too
            odd = np.setdiff1d(_disagreeing(idx, disp, split_priors, o), lost, assume_unique=True)
            if least <= len(odd) <= o.relay_split * len(idx):
                sub = dbscan_labels(src[odd], o.eps, o.min_points)
                for k in range(int(sub.max()) + 1):
                    part = odd[sub == k]
                    queue.append((part, f"{c}.p{k}", 1, flow[part].copy(), True))
    return flow, w, group, report


# the most slabs along x that _PairRegistration._near sorts the other frame's points into
SLABS = 256


def _target_clusters(dst, lab_d):
    """The other frame's clusters: their sizes (C,) and centroids (C, 3), the labels that have
    points, and a KD tree of those centroids (None when there are none)."""
    from scipy.spatial import cKDTree

    Cd = int(lab_d.max()) + 1 if len(lab_d) else 0
    okd = lab_d >= 0
    size_d = np.bincount(lab_d[okd], minlength=Cd) if Cd else np.zeros(0, int)
    cen_d = (
        (
            np.stack([np.bincount(lab_d[okd], weights=dst[okd, i], minlength=Cd) for i in range(3)], 1)
            / np.maximum(size_d, 1)[:, None]
        )
        if Cd
        else np.zeros((0, 3))
    )
    live = np.flatnonzero(size_d > 0)
    tree_cd = cKDTree(cen_d[live]) if len(live) else None
    return size_d, cen_d, live, tree_cd


class _PairRegistration:
    """The registration of one frame's clusters (src) into the other frame (dst, its KD tree
    ``tree_d`` and cluster labels), one cluster or split part at a time (``register``)."""

    def __init__(
        self, src, dst, lab_d, tree_d, o: GuideOptions, frame, direction, rng, priors, hist_cache, split_priors=()
    ):
        import open3d as o3d

        self.reg = o3d.pipelines.registration
        self.est = self.reg.TransformationEstimationPointToPoint()
        self.crit = self.reg.ICPConvergenceCriteria(max_iteration=o.max_iteration)
        self.src, self.dst, self.tree_d, self.o = src, dst, tree_d, o
        self.frame, self.direction, self.rng = frame, direction, rng
        self.priors, self.hist_cache, self.split_priors = priors, hist_cache, split_priors
        self.size_d, self.cen_d, self.live, self.tree_cd = _target_clusters(dst, lab_d)
        self.hits = {}  # by id(moved): (moved, which have a partner, corr), of the runs scored (partnered)
        self.band = 4 * o.corr  # the target points an ICP run from a start can reach
        # the other frame's points in slabs of max_motion along x (at most SLABS of them), each
        # along y (_near)
        x0, x1 = (float(dst[:, 0].min()), float(dst[:, 0].max())) if len(dst) else (0.0, 0.0)
        self.x0, self.slab = x0, max(o.max_motion, (x1 - x0) / SLABS)
        b = np.floor((dst[:, 0] - self.x0) / self.slab).astype(np.int64)
        self.by_xy = np.lexsort((dst[:, 1], b))
        self.ys = dst[self.by_xy, 1]
        self.starts = np.searchsorted(b[self.by_xy], np.arange((int(b.max()) + 2) if len(b) else 1))

    def register(self, idx, c, depth: int, pdisp, odd: bool = False):
        """``_register`` with the cluster's own correspondence distance (``_local``) as ``corr``
        for its runs, scores and decisions, kept in its report entry (``corr``) when it differs."""
        pair_o = self.o
        o = _local(self.src[idx], pair_o)
        if o is pair_o:
            return self._register(idx, c, depth, pdisp, odd)
        self.o, self.band = o, 4 * o.corr
        try:
            out = self._register(idx, c, depth, pdisp, odd)
        finally:
            self.o, self.band = pair_o, 4 * pair_o.corr
        out[0]["corr"] = o.corr
        return out

    def _register(self, idx, c, depth: int, pdisp, odd: bool = False):
        """Cluster (depth 0) or split part (depth 1, ``pdisp`` its parent's guess at its points)
        ``idx`` of src, label ``c``: its report entry, its guess (displacements), the moved
        points of the chosen motion, and whether the guess is taken (None, None, False when
        there was nothing to register it into)."""
        o, tree_d = self.o, self.tree_d
        pri = _prior_translation(idx, self.priors)
        P = self.src[idx].astype(np.float64)
        pmin, pmax = _bounds(P)
        lo, hi = pmin - (o.max_motion + o.corr), pmax + (o.max_motion + o.corr)
        near, xo = self._near_cached(P, lo, hi)
        rep = {
            "frame": self.frame,
            "direction": self.direction,
            "label": c,
            "points": len(idx),
            "fitness": 0.0,
            "moved": 0.0,
            "start": "none",
            "split": depth,
        }
        if len(near) < 3:
            return rep, None, None, False
        Qn = _Near(self.dst[near], xo)
        source = _pcd(P)
        cands = self._runs(P, pmin, pmax, Qn, source, pri, (self.frame, self.direction, c))
        if not cands:
            return rep, None, None, False
        spri = _prior_translation(idx, self.split_priors) if odd else []
        relayed = _relayed(cands, P, spri, pdisp, tree_d, o) if odd else None
        best = self._refine(relayed or _choose(cands, P, pri, depth, o), P, Qn, source)
        fit_, _, moved, name = best
        fit_, disp, mx, name = self._settle(P, moved, fit_, name, Qn, rep)
        rep.update(fitness=fit_, moved=mx, start=name)
        # a split-off part is taken only when its own motion explains it cleanly, or when another
        # registration (a prior) found the same motion and it explains the part clearly better
        # than the parent's motion does
        confirmed = depth > 0 and _agrees(disp.mean(0), pri, o) and fit_ >= _score(tree_d, P + pdisp, Qn, o) + o.margin
        # or, for a part a prior disagreed with its parent over, when a run reached the prior's
        # motion and matches its points (see _relayed)
        relayed = relayed is not None and _agrees(disp.mean(0), spri, o) and fit_ >= o.min_fitness
        rep["confirmed"] = bool(confirmed)
        rep["relayed"] = bool(relayed)
        taken = relayed if odd else fit_ >= (o.min_fitness if depth == 0 or confirmed else 1.0 - o.margin)
        return rep, disp, moved, taken

    def _near_cached(self, P, lo, hi):
        """``_near`` of the box [lo, hi] around cluster P and the order that sorts those points
        along x; the first pass keeps them in ``hist_cache`` for the relay, which registers the same
        cluster again (and takes them out)."""
        key = self._key("near", P)
        if key is not None and key in self.hist_cache:
            near, xo = self.hist_cache.pop(key)
            return near.astype(np.int64), xo.astype(np.int64)
        near = self._near(lo, hi)
        xo = np.argsort(self.dst[near, 0], kind="stable")
        if key is not None and not self.priors:  # the first pass (the relay's registrations have priors)
            self.hist_cache[key] = (near.astype(np.int32), xo.astype(np.int32))
        return near, xo

    def _near(self, lo, hi):
        """The other frame's points in the box [lo, hi] (bounds included), in index order: those
        of the slabs along x that the box meets in its y range (two binary searches a slab), then
        the box's x and z."""
        n = len(self.starts) - 1
        b0 = max(int(np.floor((lo[0] - self.x0) / self.slab)), 0)
        b1 = min(int(np.floor((hi[0] - self.x0) / self.slab)), n - 1)
        parts = [np.zeros(0, np.int64)]
        for b in range(b0, b1 + 1):
            s, e = self.starts[b], self.starts[b + 1]
            y = self.ys[s:e]
            parts.append(self.by_xy[s + np.searchsorted(y, lo[1], "left") : s + np.searchsorted(y, hi[1], "right")])
        i = np.concatenate(parts)
        q = self.dst[i]
        return np.sort(i[(q[:, 0] >= lo[0]) & (q[:, 0] <= hi[0]) & (q[:, 2] >= lo[2]) & (q[:, 2] <= hi[2])])

    # ---- the starts and the ICP runs ----

    def _icp(self, P, pmin, pmax, Qn, source, t0):
        """One point-to-point ICP run of P (``source``) from translation t0 into the other
        frame's points within ``band`` of P's box moved by t0: (score, moved points), or None
        when fewer than 3 points are there."""
        key = self._key("icp", P, np.asarray(t0, np.float64))
        if key is not None and key in self.hist_cache:
            return self._keep_hits(self.hist_cache[key])
        band = self.band
        m = Qn.box(pmin + t0 - band, pmax + t0 + band)
        out = None
        if len(m) >= 3:
            T0 = np.eye(4)
            T0[:3, 3] = t0
            r = self.reg.registration_icp(source, _pcd(Qn.Q[m]), self.o.corr, T0, self.est, self.crit)
            T = np.asarray(r.transformation)
            moved = P @ T[:3, :3].T + T[:3, 3]
            moved.flags.writeable = False  # shared with the relay's run from the same start
            out = _score_hits(self.tree_d, moved, Qn, self.o)
            out = (out[0], moved, out[1])
        if key is not None:
            self.hist_cache[key] = out
        return self._keep_hits(out)

    def _keep_hits(self, run):
        """A run (score, moved, hits) or None, its hits (when known) kept for ``partnered``."""
        if run is not None and run[2] is not None:
            self.hits[id(run[1])] = (run[1], run[2], self.o.corr)
        return run

    def partnered(self, moved, corr):
        """Which of the moved points (a chosen motion's) have a partner within corr in the other
        frame: as scored (``_score_hits``) when the same points were scored at that corr."""
        kept = self.hits.get(id(moved))
        if kept is not None and kept[0] is moved and kept[2] == corr:
            return kept[1]
        return np.isfinite(self.tree_d.query(moved, distance_upper_bound=corr)[0])

    def _key(self, kind, P, *arrays):
        """The key of a run or refinement of P in ``hist_cache`` (None without the relay, which
        alone registers a cluster again): everything its result depends on besides the frames."""
        if not self.o.relay or self.hist_cache is None:
            return None
        return (kind, self.frame, self.direction, self.o.corr, P.tobytes()) + tuple(a.tobytes() for a in arrays)

    def _starts(self, P, n, Qn, pri, key) -> list:
        """The starting translations (name, t) besides the identity: the priors' translations,
        the displacement histogram's modes (``histogram_starts``, kept in ``hist_cache`` under
        ``key`` for a cluster registered again), and the centroid shifts to up to ``max_starts``
        of the other frame's clusters of a similar size (n / 3 to 3 n points) between ``snap``
        and ``max_motion`` away."""
        o, cache = self.o, self.hist_cache
        if cache is not None and key in cache:
            hist = cache[key]
        else:
            hist = histogram_starts(P, Qn.Q, o, self.rng)
            if cache is not None:
                cache[key] = hist
        starts = [("prior", t) for t in pri] + [("histogram", t) for t in hist]
        if self.tree_cd is not None and o.max_starts > 0:
            cen, live = P.mean(0), self.live
            dd, kk = self.tree_cd.query(cen, k=min(len(live), o.max_starts * 2))
            n_c = 0
            for d_, k_ in zip(np.atleast_1d(dd), np.atleast_1d(kk)):
                k_ = live[k_] if np.isfinite(d_) else None
                if k_ is None or d_ > o.max_motion or d_ < o.snap:
                    continue
                if not (n / 3 <= self.size_d[k_] <= 3 * n):
                    continue
                starts.append(("centroid", self.cen_d[k_] - cen))
                n_c += 1
                if n_c >= o.max_starts:
                    break
        return starts

    def _runs(self, P, pmin, pmax, Qn, source, pri, key) -> list:
        """The ICP runs as candidates (score, mean displacement's length, moved points, start):
        the identity's first; when it matches under 1 - ``margin`` of the cluster (else no other
        start could win the choice), one from each start not within ``corr`` of one tried."""
        o = self.o
        r0 = self._icp(P, pmin, pmax, Qn, source, np.zeros(3))
        cands = [] if r0 is None else [(r0[0], np.linalg.norm((r0[1] - P).mean(0)), r0[1], "identity")]
        if not cands or cands[0][0] < 1.0 - o.margin:
            tried = [np.zeros(3)]
            for name, t0 in self._starts(P, len(P), Qn, pri, key):
                if min(np.linalg.norm(t0 - t) for t in tried) < o.corr:
                    continue  # ICP from nearly the same start
                tried.append(t0)
                r = self._icp(P, pmin, pmax, Qn, source, t0)
                if r is not None:
                    cands.append((r[0], np.linalg.norm((r[1] - P).mean(0)), r[1], name))
        return cands

    # ---- after the choice: refinements and the static decisions ----

    def _refine(self, best, P, Qn, source):
        """The chosen run as a pure translation when the shape fixes no rotation
        (``_drop_degenerate_rotation``), kept unless it matches clearly less; with ``plane``,
        refined by point-to-plane ICP and kept when it scores within ``margin``."""
        key = self._key("refine", P, best[2], np.array([best[0], best[1]]), np.frombuffer(best[3].encode(), np.uint8))
        if key is not None and key in self.hist_cache:
            out, hit = self.hist_cache[key]
            self._keep_hits((None, out[2], hit))
            return out
        out = self._refined(best, P, Qn, source)
        if key is not None:
            kept = self.hits.get(id(out[2]))
            self.hist_cache[key] = (
                out,
                kept[1] if kept is not None and kept[0] is out[2] and kept[2] == self.o.corr else None,
            )
        return out

    def _refined(self, best, P, Qn, source):
        o, tree_d = self.o, self.tree_d
        if o.degenerate > 0 and best[1] >= o.snap:
            moved_d = _drop_degenerate_rotation(P, best[2], tree_d, self.dst, o)
            if moved_d is not None:
                # the simpler motion wins unless it matches clearly less (the shape's outline,
                # which point-to-point ICP sees and the normals do not, may fix the rotation)
                sd, hit = _score_hits(tree_d, moved_d, Qn, o)
                if sd >= best[0] - o.margin:
                    self._keep_hits((sd, moved_d, hit))
                    best = (sd, best[1], moved_d, best[3] + "+degenerate")
        if o.plane and best[1] >= o.snap and len(P) >= 3 * o.min_points and not best[3].endswith("+degenerate"):
            # point-to-plane ICP from the chosen motion (Chen & Medioni): partial views of one
            # surface slide less along it than under point-to-point (an ablation, off by default)
            import open3d as o3d

            reg, band = self.reg, self.band
            R_, t_ = _kabsch(P, best[2])
            T0 = np.eye(4)
            T0[:3, :3], T0[:3, 3] = R_, t_
            lo_, hi_ = _bounds(best[2])
            lo_, hi_ = lo_ - band, hi_ + band
            tgt = _pcd(Qn.Q[Qn.box(lo_, hi_)])
            if len(tgt.points) >= 3:
                tgt.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(12))
                r = reg.registration_icp(source, tgt, o.corr, T0, reg.TransformationEstimationPointToPlane(), self.crit)
                T = np.asarray(r.transformation)
                mp = P @ T[:3, :3].T + T[:3, 3]
                sp = _score(tree_d, mp, Qn, o)
                if sp >= best[0] - o.margin:
                    best = (sp, best[1], mp, best[3] + "+plane")
        return best

    def _settle(self, P, moved, fit_, name, Qn, rep):
        """The guess of the chosen motion P -> moved: exactly zero for a still object's wander
        (with ``still``: ``_still``'s ratio, kept in ``rep``) or a largest displacement under
        ``snap``. Returns (score, displacements, largest displacement, start's name)."""
        o, tree_d = self.o, self.tree_d
        disp = moved - P
        mx = float(np.linalg.norm(disp, axis=1).max())
        if o.still > 0 and mx >= o.snap and np.linalg.norm(disp.mean(0)) <= (o.still_reach or o.corr):
            ratio = _still(tree_d, P, moved, o)
            rep["still_ratio"] = ratio
            if ratio <= 1.0 + o.still:
                fit_ = max(fit_, _score(tree_d, P, Qn, o))
                mx = 0.0
                name += "+still"
        if mx < o.snap:
            disp[:] = 0.0
            mx = 0.0
        return fit_, disp, mx, name


def _local(P, o: GuideOptions) -> GuideOptions:
    """The options for registering cluster P: with ``local_corr``, ``corr`` raised to
    local_corr x P's median nearest-neighbour spacing where that is more (``o`` itself
    otherwise). A sparse cluster's true motion leaves most of its points farther than the frame's
    corr from the other sweep's fresh samples of the same surface; its own spacing sets how near
    a partner can be."""
    from dataclasses import replace
    from scipy.spatial import cKDTree

    if o.local_corr <= 0 or len(P) < 2:
        return o
    h = float(np.median(cKDTree(P).query(P, k=2)[0][:, 1]))
    return replace(o, corr=o.local_corr * h) if o.local_corr * h > o.corr else o


def _choose(cands, P, pri, depth: int, o: GuideOptions):
    """The run that wins among the candidates (score, mean displacement, moved, start): of those
    within ``margin`` of the best score the least-moving (a far start must match clearly more of
    the cluster than a near one: static first); for a split part, the best-scored of those that
    agree with a prior, when one does."""
    top = max(c_[0] for c_ in cands)
    within = [c_ for c_ in cands if c_[0] >= top - o.margin]
    agree = [c_ for c_ in within if _agrees((c_[2] - P).mean(0), pri, o)] if depth > 0 else []
    return max(agree, key=lambda c_: c_[0]) if agree else min(within, key=lambda c_: c_[1])


def _reach(p, o: GuideOptions):
    """How far a motion may be from a prior p (translations, (..., 3)) and agree with it: ``corr``,
    or half the prior's length when that is more (a constant-velocity prior of a fast mover on a
    curved path is off by its change of velocity)."""
    return np.maximum(o.corr, 0.5 * np.linalg.norm(p, axis=-1))


def _trusted(w, group, report, o: GuideOptions) -> np.ndarray:
    """The weights w of a registration's guesses kept where they are trusted to split another
    registration's cluster: a cluster's registration (not a split part's) scored at least
    ``relay_trust`` (an object standing apart, matched cleanly), or a split part confirmed by a
    prior or relayed (its motion carried from such a registration). A small part taken for its
    score alone, or a cluster matched poorly, would carry a wrong motion along the sequence."""
    ok = np.array(
        [
            (r["split"] == 0 and r["fitness"] >= o.relay_trust) or r.get("confirmed", False) or r.get("relayed", False)
            for r in report
        ]
        + [False]
    )
    return (w * ok[group]).astype(np.float32)


def _relayed(cands, P, pri, pdisp, tree_d, o: GuideOptions):
    """For a split part whose prior disagreed with its parent's motion pdisp: the best-scored run
    that agrees with a prior the parent's motion does not agree with, scored at least
    ``min_fitness`` and matching all but ``margin`` of the part's points; None when there is none.
    A small object touching a big one (a pebble passing a box) scores low against the big one's
    surface beside it whatever its motion; the neighbouring pair's registration, where it stands
    apart, found its motion."""
    par = pdisp.mean(0)
    other = [p for p in pri if not _agrees(par, [p], o)]
    ok = [
        c_
        for c_ in cands
        if c_[0] >= o.min_fitness
        and _agrees((c_[2] - P).mean(0), other, o)
        and not _agrees(par, [(c_[2] - P).mean(0)], o)
        and _fitness(tree_d, c_[2], o.corr) >= 1.0 - o.margin
    ]
    return max(ok, key=lambda c_: c_[0]) if ok else None


def _agrees(t, pri, o: GuideOptions) -> bool:
    """Whether translation t is within ``_reach`` of a non-zero prior translation."""
    return any(np.linalg.norm(p) >= o.snap and np.linalg.norm(t - p) <= _reach(p, o) for p in pri)


def _disagreeing(idx, disp, priors, o: GuideOptions) -> np.ndarray:
    """The points idx whose guess disp (len(idx), 3) is farther than ``_reach`` from some prior's
    flow at them (priors: (flow (N_s, 3), weight (N_s,)))."""
    bad = np.zeros(len(idx), bool)
    for F, W in priors:
        f = F[idx]
        bad |= (W[idx] > 0) & (np.linalg.norm(disp - f, axis=1) > _reach(f, o))
    return idx[bad]


def _carried(src, dst, B, wB, o: GuideOptions):
    """The other direction's guesses carried to src: dst's guesses B (towards src) inverted at
    the src points they land on (within ``corr`` of q + B(q)): flow (N_s, 3), weight (N_s,)."""
    from scipy.spatial import cKDTree

    F = np.zeros_like(src)
    W = np.zeros(len(src), np.float32)
    m = np.flatnonzero(wB > 0)
    if len(m) == 0:
        return F, W
    d, j = cKDTree(dst[m] + B[m]).query(src, distance_upper_bound=o.corr)
    ok = np.isfinite(d)
    F[ok] = -B[m[j[ok]]]
    W[ok] = 1.0
    return F, W


def _inconsistent(src, F, grp, dst, B, wB, tree_d, o: GuideOptions) -> np.ndarray:
    """The report entries (groups) of src's guesses F that the other frame's guesses B do not
    undo (forward-backward consistency): a moved point's nearest other-frame point (within
    ``corr``) carries it back by B to within max(2 corr, |F| / 2) of where it started, for fewer
    than ``min_fitness`` of the group's points that can be checked (those landing near a point
    with a guess). A cluster laid onto another object (its own view lost to holes or occlusion)
    is carried back by that object's guess, not to where it came from."""
    least = max(o.min_points, o.min_cluster)
    idx = np.flatnonzero(grp >= 0)  # every group's points at once, counted per group
    if len(idx) == 0:
        return np.zeros(0, np.int64)
    moved = src[idx] + F[idx]
    d, j = tree_d.query(moved, distance_upper_bound=o.corr)
    ok = np.isfinite(d)
    ok[ok] = wB[j[ok]] > 0
    back = moved[ok] + B[j[ok]]
    err = np.linalg.norm(back - src[idx][ok], axis=1)
    tol = np.maximum(2 * o.corr, 0.5 * np.linalg.norm(F[idx][ok], axis=1))
    g_ok = grp[idx][ok]
    n_ok = np.bincount(g_ok, minlength=int(grp.max()) + 1)
    n_good = np.bincount(g_ok[err <= tol], minlength=len(n_ok))
    groups = np.unique(grp[idx])
    checked = groups[n_ok[groups] >= least]
    return checked[n_good[checked] / n_ok[checked] < o.min_fitness].astype(np.int64)


def keep_factors(src, F, W, grp, report, o: GuideOptions, priors=()) -> np.ndarray:
    """The factor (N_s,) of the fit's pull towards src's guesses F (weights W after the
    forward-backward check; ``grp``: the report entry of each point's guess): ``keep`` at the
    points of a trusted registration (``_trusted``) of at most ``keep_share`` of src's points
    (few enough that the field's smoothness outweighs their pull) whose mean motion exceeds
    ``corr`` and ``keep_ratio`` x the registered points' extent (their bounding box's diagonal)
    and agrees (``_agrees``) with a neighbouring pair's guess of the same points (``priors``:
    (flow (N_s, 3), weight (N_s,)), constant velocity; a fragment registered onto another one
    does not move alike in two pairs); ``keep_near``
    at the points within KEEP_REACH x that motion of them whose own guess is a trusted
    registration of more points (the bigger object the kept one passes, held at its own guesses
    where the kept pull would drag it along; not fragments, whose guesses may be wrong); 1
    elsewhere (and everywhere when keep <= 1)."""
    from scipy.spatial import cKDTree

    k = np.ones(len(src))
    if o.keep <= 1 or not np.any(grp >= 0):
        return k
    trusted = _trusted(np.asarray(W, np.float32), grp, report, o) > 0
    size = np.bincount(grp[grp >= 0])[np.maximum(grp, 0)]  # the points of each point's registration
    core = np.zeros(len(src), bool)
    for g in np.unique(grp[grp >= 0]):
        idx = np.flatnonzero(grp == g)
        if not trusted[idx].all():
            continue
        move = float(np.linalg.norm(F[idx].mean(0)))
        extent = float(np.linalg.norm(np.ptp(src[idx], axis=0)))
        small = len(idx) <= o.keep_share * len(src)
        agrees = _agrees(F[idx].mean(0), _prior_translation(idx, priors), o)
        if move > o.corr and move > o.keep_ratio * extent and small and agrees:
            core[idx] = True
            d = cKDTree(src[idx]).query(src, distance_upper_bound=KEEP_REACH * move)[0]
            near = np.isfinite(d) & trusted & (size > len(idx))
            k[near] = np.maximum(k[near], max(o.keep_near, 1.0))
    k[core] = o.keep
    return k


def _landed(src, F, dst, G, wG, tree_d, o: GuideOptions):
    """The other pair's guesses G of dst (weights wG) at the dst point each src point lands on
    under F (the nearest within ``corr``): flow (N_s, 3), weight (N_s,)."""
    d, j = tree_d.query(src + F, distance_upper_bound=o.corr)
    ok = np.isfinite(d)
    out, w = np.zeros_like(src), np.zeros(len(src), np.float32)
    out[ok] = G[j[ok]]
    w[ok] = wG[j[ok]]
    return out, w


def _frame_labels(points, o: GuideOptions) -> np.ndarray:
    """A frame's DBSCAN labels: at ``eps``; with ``eps_grow``, the radius grows where the points
    thin out (``clusters.density_dbscan_labels``): a LiDAR's rings spread with range, so a fixed
    radius that keeps near objects apart cuts a car 25-30 m away into dozens of fragments, each
    too small or too flat to register."""
    from taichi_flow.engine import clusters

    if o.eps_grow > 0:
        return clusters.density_dbscan_labels(points, o.eps, o.min_points, o.eps_grow)
    return clusters.dbscan_labels(points, o.eps, o.min_points)


def rigid_guide(frames, options: GuideOptions) -> Guide:
    """The guide of a list of T >= 2 frames (N_t, 3) in model units."""
    from scipy.spatial import cKDTree

    frames = [np.asarray(p, np.float64).reshape(-1, 3) for p in frames]
    T = len(frames)
    if T < 2:
        raise ValueError(f"a rigid guide needs at least 2 frames, got {T}")
    o = options
    rng = np.random.default_rng(o.seed)
    cache = {}
    labels = None if o.joint else [_frame_labels(p, o) for p in frames]
    trees = [cKDTree(p) for p in frames]
    fw = [np.zeros_like(p) for p in frames]
    bw = [np.zeros_like(p) for p in frames]
    wf = [np.zeros(len(p), np.float32) for p in frames]
    wb = [np.zeros(len(p), np.float32) for p in frames]
    labs = []
    for t in range(T - 1):
        if o.joint:
            lab = _frame_labels(np.concatenate([frames[t], frames[t + 1]]), o)
            labs.append((lab[: len(frames[t])], lab[len(frames[t]) :]))
        else:
            labs.append((labels[t], labels[t + 1]))
    groups, reports = [None] * (T - 1), [None] * (T - 1)

    def check(t):
        """Forward-backward consistency of pair t: the groups either direction's guesses do not
        carry back are dropped."""
        g1, g2 = groups[t]
        r1, r2 = reports[t]
        bad1 = _inconsistent(frames[t], fw[t], g1, frames[t + 1], bw[t + 1], wb[t + 1], trees[t + 1], o)
        bad2 = _inconsistent(frames[t + 1], bw[t + 1], g2, frames[t], fw[t], wf[t], trees[t], o)
        for F, W, g, r, bad in ((fw[t], wf[t], g1, r1, bad1), (bw[t + 1], wb[t + 1], g2, r2, bad2)):
            m = np.isin(g, bad)
            F[m] = 0.0
            W[m] = 0.0
            for b in bad:
                r[b]["inconsistent"] = True

    for t in range(T - 1):
        la, lb = labs[t]
        fw[t], wf[t], g1, r1 = _register_pair(
            frames[t], frames[t + 1], la, lb, trees[t + 1], o, t, +1, rng, hist_cache=cache
        )
        bw[t + 1], wb[t + 1], g2, r2 = _register_pair(
            frames[t + 1], frames[t], lb, la, trees[t], o, t + 1, -1, rng, hist_cache=cache
        )
        groups[t], reports[t] = (g1, g2), (r1, r2)
    if o.relay:
        # again, last pair first, each registration with the guesses of the others as priors: the
        # backward one (t+1 -> t) with the forward guess of t+1 just made (constant velocity: the
        # guess towards t+2, reversed) and the forward one carried back; the forward one (t -> t+1)
        # with the backward guess of t+1 just made, carried back, and the backward guess of t
        # (towards t-1), reversed. A motion found where an object stands apart (the pebble clear of
        # the box) is so relayed along the sequence to the frames where DBSCAN merges it
        for t in range(T - 2, -1, -1):
            la, lb = labs[t]
            pb = [_carried(frames[t + 1], frames[t], fw[t], wf[t], o)]
            sb = []  # the priors that may split a cluster: this pass's trusted guesses (see _trusted)
            if t + 1 < T - 1:
                pb.append((-fw[t + 1], wf[t + 1].copy()))
                sb.append((-fw[t + 1], _trusted(wf[t + 1], groups[t + 1][0], reports[t + 1][0], o)))
            bw[t + 1], wb[t + 1], g2, r2 = _register_pair(
                frames[t + 1], frames[t], lb, la, trees[t], o, t + 1, -1, rng, pb, cache, sb
            )
            pf = [_carried(frames[t], frames[t + 1], bw[t + 1], wb[t + 1], o)]
            sf = [_carried(frames[t], frames[t + 1], bw[t + 1], _trusted(wb[t + 1], g2, r2, o), o)]
            if t > 0:
                pf.append((-bw[t], wb[t].copy()))
            fw[t], wf[t], g1, r1 = _register_pair(
                frames[t], frames[t + 1], la, lb, trees[t + 1], o, t, +1, rng, pf, cache, sf
            )
            groups[t], reports[t] = (g1, g2), (r1, r2)
    report = []
    for t in range(T - 1):
        if o.cycle:
            check(t)
        report += reports[t][0] + reports[t][1]
    kf = kb = None
    if o.keep > 1:
        kf, kb = [np.ones(len(p)) for p in frames], [np.ones(len(p)) for p in frames]
        for t in range(T - 1):
            # the neighbouring pairs' guesses of the same motion: the pair before reversed, the
            # pair after where the points land (constant velocity)
            (g1, g2), (r1, r2) = groups[t], reports[t]
            pf = [(-bw[t], wb[t])] if t > 0 else []
            pb = [(-fw[t + 1], wf[t + 1])] if t + 1 < T - 1 else []
            if t + 1 < T - 1:
                pf.append(_landed(frames[t], fw[t], frames[t + 1], fw[t + 1], wf[t + 1], trees[t + 1], o))
            if t > 0:
                pb.append(_landed(frames[t + 1], bw[t + 1], frames[t], bw[t], wb[t], trees[t], o))
            kf[t] = keep_factors(frames[t], fw[t], wf[t], g1, r1, o, pf)
            kb[t + 1] = keep_factors(frames[t + 1], bw[t + 1], wb[t + 1], g2, r2, o, pb)
    return Guide(forward=fw, backward=bw, wf=wf, wb=wb, clusters=report, kf=kf, kb=kb)


# the farthest a cluster is looked for between frames, metres, by preset (a vehicle at 40 m/s at
# 10 Hz; a hand-moved garment or object)
MAX_MOTION_M = {"tabletop": 0.3, "lidar": 4.0}
# least cluster size registered, by preset (ICP-Flow's min_cluster_size on LiDAR; elsewhere min_points)
MIN_CLUSTER = {"lidar": 20}
# the static decision (GuideOptions.still) by preset: on LiDAR, ICP slides static clusters along
# their resampled surface by a few cm; at 1.0 (the unmoved cluster's mean NN distance at most twice
# the moved one's, for mean motions up to corr) those wanders are zero (benchmarks/lidar_static.py);
# a slower mover than corr per frame (a slow walker) can be called still
STILL = {"lidar": 1.0}
# LiDAR's spacing grows with range: DBSCAN's radius (GuideOptions.eps_grow) and each cluster's
# correspondence distance (GuideOptions.local_corr) follow the local spacing there
# (benchmarks/lidar_static.py: cars 24-31 m away were cut into fragments and matched at under
# half their points by their true motion)
EPS_GROW = {"lidar": 2.0}
LOCAL_CORR = {"lidar": 2.0}
# the factor of the fit's pull on a small fast object's guesses (GuideOptions.keep) by preset: on
# the tabletop, 100 x the guide weight holds a 2 cm pebble thrown 3 cm a frame (BENCHMARKS.md, "The
# guides: coverage and cost"); not measured on LiDAR, where it is off
KEEP = {"tabletop": 100.0}
KEEP_REACH = 2.0  # keep_factors: the neighbours of a kept cluster within this many times its motion
# lengths relative to the fitted points' spacing (median nearest-neighbour distance in a frame)
EPS_SPACING, CORR_SPACING, SNAP_SPACING = 2.5, 2.0, 0.5
# the DBSCAN radius of the presets in KDIST_PRESETS (uneven sampling: LiDAR rings): the
# EPS_QUANTILE quantile of the points' k-distance (k = min_points, the point itself counted as
# Open3D counts it), so that that fraction of the points are core points. Other presets (RGB-D:
# even sampling, but flying pixels and holes that fatten the k-distance's tail) keep
# EPS_SPACING x the median spacing.
EPS_QUANTILE = 0.95
KDIST_PRESETS = ("lidar",)
LENGTHS = ("eps", "max_motion", "corr", "snap", "hist_bin", "max_vertical")


def spacing(frames, max_points: int = 20000, seed: int = 0) -> float:
    """The median distance from a point to its nearest neighbour in its own frame (model units),
    over up to 3 frames."""
    return float(np.median(_kdist(frames, 2, max_points, seed)))


def dbscan_radius(
    frames, min_points: int, quantile: float = EPS_QUANTILE, max_points: int = 20000, seed: int = 0
) -> float:
    """The DBSCAN radius from the k-distance graph (Ester et al. 1996; Schubert et al. 2017):
    the ``quantile`` quantile, over up to 3 frames, of the distance from a point to its
    (min_points - 1)-th nearest other point, i.e. the radius at which that fraction of the points
    have min_points points (themselves included) within it and are DBSCAN core points. Holds for
    even sampling and for LiDAR rings, whose spacing grows with range and differs along and
    across rings."""
    return float(np.quantile(_kdist(frames, int(min_points), max_points, seed), quantile))


def _kdist(frames, k: int, max_points: int, seed: int) -> np.ndarray:
    """Distances from (a seeded subsample of) the points of up to 3 frames to their (k-1)-th
    nearest other point of the same frame."""
    from scipy.spatial import cKDTree

    d = []
    for i in np.unique(np.linspace(0, len(frames) - 1, min(3, len(frames))).round().astype(int)):
        p = np.asarray(frames[i], np.float64)
        if len(p) < k:
            continue
        q = p if len(p) <= max_points else p[np.random.default_rng([seed, i]).choice(len(p), max_points, replace=False)]
        d.append(cKDTree(p).query(q, k=k)[0][:, k - 1])
    if not d:
        raise ValueError(f"a rigid guide needs frames with at least {k} points")
    return np.concatenate(d)


# the relay pass carries each pair's motion into the next as priors; on two frames there is no next
# pair, and registering both directions again with each other's guess doubled the guide's time for
# no gain (the AV2 pair's plain fit: guide 6.0 -> 4.0 s, dynamic normalised EPE 0.420 -> 0.416,
# static 2.5 -> 2.6 mm; BENCHMARKS.md, "Where a plain fit's time goes")
RELAY_FRAMES = 3


def options_for(frames, preset: str, scale: float, **overrides) -> GuideOptions:
    """The guide's options for frames (model units) of a recording fitted with ``preset`` at
    ``scale``: DBSCAN radius, ICP correspondence and snap from the points' spacing, the search
    reach from the preset (``MAX_MOTION_M``), the relay pass for three frames or more (``RELAY_FRAMES``).
    ``overrides``: GuideOptions fields, lengths in METRES (eps, max_motion, corr, snap, hist_bin,
    max_vertical), others as they are."""
    h = spacing(frames)
    min_points = int(overrides.get("min_points", 5))
    o = dict(
        min_points=min_points,
        max_motion=MAX_MOTION_M.get(preset, 0.3) * scale,
        corr=CORR_SPACING * h,
        snap=SNAP_SPACING * h,
        min_cluster=MIN_CLUSTER.get(preset, 0),
        still=STILL.get(preset, 0.0),
        relay=len(frames) >= RELAY_FRAMES,
        eps_grow=EPS_GROW.get(preset, 0.0),
        local_corr=LOCAL_CORR.get(preset, 0.0),
        keep=KEEP.get(preset, 0.0),
    )
    if "eps" not in overrides:
        o["eps"] = (
            (dbscan_radius(frames, min_points) if min_points >= 2 else float("nan"))
            if preset in KDIST_PRESETS
            else EPS_SPACING * h
        )
    for k, v in overrides.items():
        o[k] = v * scale if k in LENGTHS else v
    return GuideOptions(**o)


def fragmentation(points, preset: str, scale: float, max_points: int | None, seed: int = 0) -> dict:
    """How the rigid guide's DBSCAN splits a recording: on its first and middle frames (``points``:
    a list of (N_i, 3) arrays, metres), each sampled as the fit samples it (``max_points``, the
    seeded cap), in model units at ``scale``, the clusters the guide would register (at least
    ``min_cluster`` points) per frame and their mean size in points. A rendered tabletop (its table
    plane removed) splits into a few clusters of hundreds of points; a room-scale garment or body
    seen by a Kinect-class sensor into hundreds of clusters of a few dozen points (noise, holes,
    flying pixels and the cap's sparse sample of large surfaces cut them apart; so does a tabletop
    whose table is kept): rigid registration of such fragments follows nothing
    (``presets.guide_for``)."""
    from capture.preprocess import cap_indices
    from taichi_flow.engine.clusters import dbscan_labels

    T = len(points)
    chosen = sorted({0, T // 2})
    frames = []
    for t in chosen:
        p = np.asarray(points[t], np.float64).reshape(-1, 3)
        frames.append(p[cap_indices(len(p), max_points, seed, t)] * scale)
    o = options_for(frames, preset, scale)
    least = o.min_cluster or o.min_points
    counts, sizes = [], []
    for p in frames:
        lab = dbscan_labels(p, o.eps, o.min_points)
        n = np.bincount(lab[lab >= 0]) if np.any(lab >= 0) else np.zeros(0, np.int64)
        n = n[n >= least]
        counts.append(int(len(n)))
        sizes.extend(n.tolist())
    return {
        "frames": chosen,
        "clusters_per_frame": float(np.mean(counts)),
        "points_per_cluster": float(np.mean(sizes)) if sizes else 0.0,
    }
