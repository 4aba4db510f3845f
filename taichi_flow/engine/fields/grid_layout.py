"""The grid field's layout, built once in NumPy: which vertices are stored, the cell table
and its hash, and the vertices' neighbours for the priors (see ``grid.py`` for the field).

Cells are keyed by (fl, i, j, k): fl = frame * L + level, (i, j, k) the cell's integer
coordinates from the grid's origin at that level's cell size, packed into one int64
(``pack``). The hash (``hash_slots``) is the same function as the Taichi lookup's
(``grid_kernels._lookup``): both must agree bit for bit, and ``tests/test_field_grid.py``
checks that every stored cell is found.
"""

from __future__ import annotations

import math

import numpy as np

COORD_BITS = 15  # i, j, k in [0, 2^15): 32768 cells per axis per level
COORD_MAX = 1 << COORD_BITS
EMPTY = -1  # an empty hash slot


# ---- hashing (identical in NumPy and Taichi) ----------------------------------------------


def hash_slots(fl, i, j, k, mask):
    """uint32 mixing hash of (fl, i, j, k) int arrays -> slots in [0, mask]."""
    u = np.uint32
    with np.errstate(over="ignore"):
        h = (
            (i.astype(u) * u(73856093))
            ^ (j.astype(u) * u(19349663))
            ^ (k.astype(u) * u(83492791))
            ^ (fl.astype(u) * u(40503))
        )
        h ^= h >> u(16)
        h *= u(0x45D9F3B)
        h ^= h >> u(16)
    return (h & u(mask)).astype(np.int64)


def pack(fl, i, j, k):
    fl, i, j, k = (np.asarray(a, np.int64) for a in (fl, i, j, k))
    return ((fl * COORD_MAX + i) * COORD_MAX + j) * COORD_MAX + k


def unpack_ijk(keys: np.ndarray) -> np.ndarray:
    """The voxel coordinates (N, 3) int64 of keys that ``pack`` made (the frame-level part dropped)."""
    keys = np.asarray(keys, np.int64)
    return np.stack([keys // (COORD_MAX * COORD_MAX) % COORD_MAX, keys // COORD_MAX % COORD_MAX, keys % COORD_MAX], 1)


# ---- layout -------------------------------------------------------------------------------

CORNERS = np.array([[a, b, c] for c in (0, 1) for b in (0, 1) for a in (0, 1)], np.int64)


def dilation(m: int) -> np.ndarray:
    """The (2m+1)^3 voxel offsets of a dilation by m voxels."""
    r = np.arange(-m, m + 1)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def build_vertices(frames, cells, reach: int, margin: int):
    """Stored vertices of every (frame, level): voxels occupied by frames k-reach..k+reach,
    dilated by ``margin`` voxels, and their 8 corners.

    frames: list of T (N_i, 3) float64 model units. Returns (origin (3,) float64, ijk (V, 3)
    int32, fl (V,) int32 = frame * L + level), sorted by packed key.
    """
    T, L = len(frames), len(cells)
    allp = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in frames])
    if len(allp) == 0:
        raise ValueError("GridField: the frames hold no points")
    if not np.isfinite(allp).all():
        raise ValueError("GridField: the frames hold non-finite coordinates")
    # origin: far enough below every point that dilated coordinates stay >= 0 at every level
    origin = allp.min(0) - (margin + 2) * max(cells)
    ext = allp.max(0) - origin
    for h in cells:
        if np.ceil(ext.max() / h) + margin + 2 >= COORD_MAX:
            raise ValueError(
                f"GridField: cell size {h} model units gives more than {COORD_MAX} cells "
                f"across the sequence's extent {ext.max():.1f}: use larger cells or a smaller scale"
            )
    dil = dilation(margin)
    ijk_all, fl_all = [], []
    for l, h in enumerate(cells):
        occ = [
            np.unique(np.floor((np.asarray(p, np.float64).reshape(-1, 3) - origin) / h).astype(np.int64), axis=0)
            for p in frames
        ]
        for k in range(T):
            cells_k = np.unique(np.concatenate(occ[max(0, k - reach) : k + reach + 1]), axis=0)
            cells_k = np.unique((cells_k[:, None, :] + dil[None]).reshape(-1, 3), axis=0)
            verts = np.unique((cells_k[:, None, :] + CORNERS[None]).reshape(-1, 3), axis=0)
            ijk_all.append(verts)
            fl_all.append(np.full(len(verts), k * L + l, np.int64))
    ijk = np.concatenate(ijk_all)
    fl = np.concatenate(fl_all)
    order = np.argsort(pack(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2]), kind="stable")
    return origin, ijk[order].astype(np.int32), fl[order].astype(np.int32)


def build_hash(keys: np.ndarray, fl, ijk):
    """Open-addressing table for unique packed int64 cell ``keys`` (M,) with their (fl, ijk) ->
    (table_keys (C,) int64, -1 empty; table_vals (C,) int32 row in the cell table; mask = C - 1);
    C = power of two >= 2 M; linear probing, filled in rounds (one winner per free slot)."""
    V = len(keys)
    C = 1 << max(4, int(math.ceil(math.log2(max(2 * V, 2)))))
    mask = C - 1
    tk = np.full(C, EMPTY, np.int64)
    tv = np.full(C, -1, np.int32)
    home = hash_slots(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2], mask)
    pending = np.arange(V)
    probe = 0
    while len(pending):
        slot = (home[pending] + probe) & mask
        free = tk[slot] == EMPTY
        cand, cslot = pending[free], slot[free]
        # one winner per free slot this round; the rest probe on
        _, first = np.unique(cslot, return_index=True)
        win = cand[first]
        tk[cslot[first]] = keys[win]
        tv[cslot[first]] = win
        placed = np.zeros(V, bool)
        placed[win] = True
        pending = pending[~placed[pending]]
        probe += 1
    return tk, tv, mask


def find(keys: np.ndarray, fl, ijk) -> np.ndarray:
    """Index of each packed (fl, ijk) in the sorted unique ``keys``, -1 where absent."""
    kk = pack(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2])
    pos = np.minimum(np.searchsorted(keys, kk), len(keys) - 1)
    return np.where(keys[pos] == kk, pos, -1)


def build_cells(keys: np.ndarray, fl, ijk):
    """Lookup cells: every cell with at least one stored corner (so the zero-outside rule is
    continuous), as (cell_fl (M,), cell_ijk (M, 3), corner vertex ids (M, 8) int32, -1 where
    that corner is not stored), corner c = (c & 1, c >> 1 & 1, c >> 2 & 1)."""
    cand_ijk = (ijk[:, None, :].astype(np.int64) - CORNERS[None]).reshape(-1, 3)
    cand_fl = np.repeat(fl.astype(np.int64), 8)
    ckeys, first = np.unique(pack(cand_fl, cand_ijk[:, 0], cand_ijk[:, 1], cand_ijk[:, 2]), return_index=True)
    cfl, cijk = cand_fl[first], cand_ijk[first]
    ok = (cijk >= 0).all(1)
    cfl, cijk, ckeys = cfl[ok], cijk[ok], ckeys[ok]
    corners = np.stack([find(keys, cfl, cijk + CORNERS[c]) for c in range(8)], 1)
    return ckeys, cfl, cijk, corners.astype(np.int32)


def neighbour_table(keys: np.ndarray, fl, ijk, L: int) -> np.ndarray:
    """(V, 8) int32 neighbours of each vertex: -x, +x, -y, +y, -z, +z in its (frame, level),
    then the same vertex in frames k-1 and k+1; -1 where not stored."""
    cols = []
    for ax in range(3):
        for step in (-1, 1):
            nb = ijk.astype(np.int64).copy()
            nb[:, ax] += step
            cols.append(find(keys, fl, nb))
    for step in (-L, L):
        cols.append(find(keys, fl.astype(np.int64) + step, ijk))
    return np.stack(cols, 1).astype(np.int32)
