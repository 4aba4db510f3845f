"""An independent NumPy statement of the EulerFlow window cost (docs/objective.md §2.4), for tests.

Written from the spec, not from taichi_flow's code: an MLP over a flat PyTorch-ordered parameter
vector (per Linear layer: weight (out, in) row-major, then bias), brute-force nearest neighbours,
and the five terms summed plainly. float64 throughout.
"""

import numpy as np


def mlp_layers(params, depth, width, n_in=5, n_out=3):
    sizes = [n_in] + [width] * depth + [n_out]
    layers, o = [], 0
    for i in range(len(sizes) - 1):
        fi, fo = sizes[i], sizes[i + 1]
        W = params[o : o + fi * fo].reshape(fo, fi)
        o += fi * fo
        b = params[o : o + fo]
        o += fo
        layers.append((W, b))
    assert o == len(params), (o, len(params))
    return layers


def mlp(layers, x, t, d):
    h = np.concatenate([x, np.full((len(x), 1), t), np.full((len(x), 1), d)], 1)
    for i, (W, b) in enumerate(layers):
        h = h @ W.T + b
        if i < len(layers) - 1:
            h = np.maximum(h, 0)
    return h


def one_sided(X, Y, tau=2.0):
    if len(X) == 0:
        return 0.0
    if len(Y) == 0:
        return 0.0
    d2 = ((X[:, None, :] - Y[None, :, :]) ** 2).sum(-1).min(1)
    return float(np.where(d2 < tau, d2, 0.0).mean())


def pc(X, Y, tau=2.0):
    return one_sided(X, Y, tau) + one_sided(Y, X, tau)


def speed(F, v=6.0):
    r = np.maximum(np.linalg.norm(F, axis=1) - v, 0)
    return float(r.mean() + 0.5 * (r**2).mean())


def window_cost(layers, P, a, W=5, K=3, tau=2.0, v=6.0, cycle_weight=1.0, advance_time=False):
    N = len(P)
    W = min(W, N)
    tf = lambda t: 0.0 if N == 1 else t / (N - 1) - 0.5
    f = lambda x, t, d: mlp(layers, x, tf(t), d)
    last = a + W - 1
    c = 0.0
    for t in range(a, last):
        F = f(P[t], t, 1.0)
        c += pc(P[t] + F, P[t + 1], tau) + speed(F, v)
    for t in range(a + 1, last + 1):
        F = f(P[t], t, -1.0)
        c += pc(P[t] + F, P[t - 1], tau) + speed(F, v)
    if K > 1:
        for d, anchors in ((1, range(a, last - K + 1)), (-1, range(a + K, last + 1))):
            for t in anchors:
                X = P[t]
                for j in range(1, K + 1):
                    tj = t + (j - 1) * d if advance_time else t
                    X = X + f(X, tj, float(d))
                    c += pc(X, P[t + j * d], tau)
    for t in range(a, last):
        Q = P[t] + f(P[t], t, 1.0)
        R = Q + f(Q, t + 1, -1.0)
        c += cycle_weight * float((1.0 / (1.0 + np.exp(-np.linalg.norm(R - P[t], axis=1)))).mean())
    return c
