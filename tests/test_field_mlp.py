"""MLPField against a NumPy statement of the network (values) and finite differences (gradients)."""

import numpy as np
import pytest

from taichi_flow.engine import kernels
from taichi_flow.engine.fields import make_field
from taichi_flow.engine.fields.mlp import (
    MLPField,
    init_params,
    layer_offsets,
    layer_sizes,
    num_params,
    params_from_torch_state,
)

LAYOUTS = ["cpu", "gpu"]


# ---- NumPy oracle --------------------------------------------------------------------------


def np_layers(params, depth, width):
    """[(W (out, in), b (out,)), ...] from the flat PyTorch-order vector."""
    out = []
    for (fin, fout), (wo, bo) in zip(layer_sizes(depth, width), layer_offsets(depth, width)):
        out.append((params[wo : wo + fin * fout].reshape(fout, fin), params[bo : bo + fout]))
    return out


def np_forward(params, x, t, d, depth, width):
    """(N, 3) float64 output of the ReLU MLP on [x, y, z, t, d]."""
    h = np.concatenate([x, np.full((len(x), 1), t), np.full((len(x), 1), d)], 1)
    layers = np_layers(np.asarray(params, np.float64), depth, width)
    for k, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if k < len(layers) - 1:
            h = np.maximum(h, 0)
    return h


def run_forward(field, x, t, d, save=True):
    xs = kernels.from_numpy(x)
    out = kernels.ndarray((len(x), 3))
    h = field.forward(xs, t, d, out, save=save)
    return h, out.to_numpy()


def run_backward(field, h, g, gx0=None):
    go = kernels.from_numpy(g)
    gx = kernels.from_numpy(np.zeros_like(g) if gx0 is None else gx0)
    field.backward(h, go, gx)
    return field.grads.to_numpy(), gx.to_numpy()


def points(n, seed=0, scale=2.0):
    return np.random.default_rng(seed).uniform(-scale, scale, (n, 3))


# ---- construction ------------------------------------------------------------------------


def test_parameter_count_layout_and_init(ti32):
    assert num_params(8, 128) == 116_739  # docs/objective.md §1
    assert num_params(18, 128) == 281_859
    f = MLPField()
    assert f.num_params == 116_739 and f.kind == "mlp"
    p = init_params(3, 16, seed=5)
    assert np.array_equal(p, init_params(3, 16, seed=5))
    assert not np.array_equal(p, init_params(3, 16, seed=6))
    for (fin, fout), (w, b) in zip(layer_sizes(3, 16), np_layers(p, 3, 16)):
        a = np.sqrt(6 / (fin + fout))
        assert w.shape == (fout, fin) and np.all(np.abs(w) <= a) and np.abs(w).max() > 0.8 * a
        assert np.all(b == 0)


def test_config_round_trip(ti32):
    f = MLPField(depth=3, width=16, seed=2)
    cfg = f.config()
    assert cfg == {"kind": "mlp", "depth": 3, "width": 16, "inputs": ["x", "y", "z", "t", "d"], "activation": "relu"}
    g = make_field(cfg, seed=2)
    assert isinstance(g, MLPField) and (g.depth, g.width) == (3, 16)
    assert np.array_equal(g.params.to_numpy(), f.params.to_numpy())
    with pytest.raises(ValueError, match="activation"):
        MLPField.from_config({**cfg, "activation": "sinc"})


# ---- forward -----------------------------------------------------------------------------


@pytest.mark.parametrize("layout", LAYOUTS)
def test_forward_matches_numpy_float32(ti32, layout):
    f = MLPField(depth=8, width=128, seed=1, layout=layout)
    x = points(37, seed=1)  # 37: not a multiple of any register block
    h, out = run_forward(f, x, 0.25, -1.0, save=False)
    assert h is None  # no tape slot taken
    ref = np_forward(f.params.to_numpy().astype(np.float64), x.astype(np.float32), 0.25, -1.0, 8, 128)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    _, out_saved = run_forward(f, x, 0.25, -1.0, save=True)
    # the saving forward is another compiled kernel: equal to float32 rounding, not bit for bit
    np.testing.assert_allclose(out_saved, out, rtol=1e-6, atol=1e-6 * np.abs(out).max())


@pytest.mark.parametrize("layout", LAYOUTS)
def test_forward_matches_numpy_float64(ti64, layout):
    f = MLPField(depth=3, width=24, seed=3, layout=layout)
    x = points(50, seed=2)
    for t, d in [(-0.5, 1.0), (0.1, -1.0)]:
        _, out = run_forward(f, x, t, d)
        np.testing.assert_allclose(out, np_forward(f.params.to_numpy(), x, t, d, 3, 24), rtol=1e-12, atol=1e-12)


# ---- backward ----------------------------------------------------------------------------


def fd_param_grad(params, x, t, d, g, depth, width, eps=1e-6):
    """d/dθ sum(g * f(x)) by central differences on the NumPy network, every coordinate."""
    out = np.empty_like(params)
    for i in range(len(params)):
        p1, p2 = params.copy(), params.copy()
        p1[i] += eps
        p2[i] -= eps
        out[i] = np.sum(g * (np_forward(p1, x, t, d, depth, width) - np_forward(p2, x, t, d, depth, width))) / (2 * eps)
    return out


def fd_input_grad(params, x, t, d, g, depth, width, eps=1e-6):
    out = np.zeros_like(x)
    for c in range(3):
        e = np.zeros_like(x)
        e[:, c] = eps
        fp, fm = np_forward(params, x + e, t, d, depth, width), np_forward(params, x - e, t, d, depth, width)
        out[:, c] = np.sum(g * (fp - fm), axis=1) / (2 * eps)  # each point's output depends on its own input only
    return out


@pytest.mark.parametrize("layout", LAYOUTS)
def test_backward_matches_finite_differences_small(ti64, layout):
    depth, width = 3, 16
    f = MLPField(depth=depth, width=width, seed=4, layout=layout)
    rng = np.random.default_rng(7)
    p = f.params.to_numpy() + rng.normal(0, 0.05, f.num_params)  # non-zero biases too
    f.load_params(p)
    x, g = points(13, seed=3), rng.normal(size=(13, 3))
    h, _ = run_forward(f, x, 0.3, 1.0)
    f.zero_grad()
    grads, gx = run_backward(f, h, g)
    np.testing.assert_allclose(grads, fd_param_grad(p, x, 0.3, 1.0, g, depth, width), rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(gx, fd_input_grad(p, x, 0.3, 1.0, g, depth, width), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_backward_default_size_finite_differences(ti64, layout):
    """Default depth 8, width 128: a few random parameter coordinates (FD through the field
    itself) and the input gradient."""
    f = MLPField(seed=0, layout=layout)
    rng = np.random.default_rng(11)
    x, g = points(29, seed=5), rng.normal(size=(29, 3))
    p = f.params.to_numpy() + rng.normal(0, 0.01, f.num_params)
    f.load_params(p)
    h, _ = run_forward(f, x, -0.2, -1.0)
    f.zero_grad()
    grads, gx = run_backward(f, h, g)
    eps = 1e-6
    offs = layer_offsets(8, 128)
    coords = list(rng.integers(0, f.num_params, 6)) + [offs[0][0] + 3, offs[4][1] + 7, offs[8][0] + 5, f.num_params - 1]
    for i in coords:
        p1, p2 = p.copy(), p.copy()
        p1[i] += eps
        p2[i] -= eps
        f.load_params(p1)
        _, o1 = run_forward(f, x, -0.2, -1.0, save=False)
        f.load_params(p2)
        _, o2 = run_forward(f, x, -0.2, -1.0, save=False)
        fd = np.sum(g * (o1 - o2)) / (2 * eps)
        assert abs(grads[i] - fd) <= 1e-6 * max(1.0, abs(fd)), (i, grads[i], fd)
    np.testing.assert_allclose(gx, fd_input_grad(p, x, -0.2, -1.0, g, 8, 128), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_backward_accumulates(ti64, layout):
    f = MLPField(depth=3, width=16, seed=1, layout=layout)
    x = points(20, seed=8)
    g = np.random.default_rng(3).normal(size=(20, 3))
    h, _ = run_forward(f, x, 0.0, 1.0)
    f.zero_grad()
    once, gx_once = run_backward(f, h, g)
    gx0 = np.random.default_rng(4).normal(size=(20, 3))
    twice, gx_acc = run_backward(f, h, g, gx0=gx0)  # second call on the same handle
    np.testing.assert_allclose(twice, 2 * once, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(gx_acc, gx0 + gx_once, rtol=1e-12, atol=1e-14)
    # grad_x=None skips the input gradient but still accumulates into grads
    f.backward(h, kernels.from_numpy(g), None)
    np.testing.assert_allclose(f.grads.to_numpy(), 3 * once, rtol=1e-12, atol=1e-14)
    f.zero_grad()
    assert not f.grads.to_numpy().any()


@pytest.mark.parametrize("layout", LAYOUTS)
def test_tape_reuse_and_variable_n(ti64, layout):
    """Several saved evaluations with different N, backward in any order; after reset_tape the
    slots are reused (and grow) and old handles are refused."""
    depth, width = 2, 8
    f = MLPField(depth=depth, width=width, seed=9, layout=layout)
    p = f.params.to_numpy()
    rng = np.random.default_rng(0)

    def expected(x, t, d, g):
        return fd_param_grad(p, x, t, d, g, depth, width), fd_input_grad(p, x, t, d, g, depth, width)

    for n_list in ([5, 17, 1], [40, 3, 1500, 9]):  # the second round grows slots past their capacity
        f.reset_tape()
        runs = []
        for i, n in enumerate(n_list):
            x, g = points(n, seed=10 + i), rng.normal(size=(n, 3))
            h, out = run_forward(f, x, 0.1 * i, (-1.0) ** i)
            np.testing.assert_allclose(
                out, np_forward(p, x, 0.1 * i, (-1.0) ** i, depth, width), rtol=1e-12, atol=1e-12
            )
            runs.append((h, x, g, 0.1 * i, (-1.0) ** i))
        assert sorted(r[0] for r in runs) == list(range(len(n_list)))
        for h, x, g, t, d in reversed(runs):
            f.zero_grad()
            grads, gx = run_backward(f, h, g)
            eg, egx = expected(x, t, d, g)
            np.testing.assert_allclose(grads, eg, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(gx, egx, rtol=1e-6, atol=1e-8)
    f.reset_tape()
    with pytest.raises(ValueError, match="handle"):
        f.backward(runs[0][0], kernels.from_numpy(runs[0][2]))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_one_and_zero_points(ti64, layout):
    """N = 1 works through forward and backward; N = 0 (Taichi has no empty ndarrays, so it
    reaches the field only through NumPy helpers) returns an empty result."""
    f = MLPField(depth=2, width=8, layout=layout)
    x, g = points(1, seed=3), np.array([[0.5, -1.0, 2.0]])
    h, out = run_forward(f, x, 0.0, 1.0)
    np.testing.assert_allclose(out, np_forward(f.params.to_numpy(), x, 0.0, 1.0, 2, 8), rtol=1e-12)
    f.zero_grad()
    grads, gx = run_backward(f, h, g)
    np.testing.assert_allclose(grads, fd_param_grad(f.params.to_numpy(), x, 0.0, 1.0, g, 2, 8), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(gx, fd_input_grad(f.params.to_numpy(), x, 0.0, 1.0, g, 2, 8), rtol=1e-6, atol=1e-9)
    assert f.evaluate(np.zeros((0, 3)), 0.0, 1.0).shape == (0, 3)


def test_bad_shapes_are_refused(ti32):
    f = MLPField(depth=2, width=8)
    with pytest.raises(ValueError, match=r"x has shape \(4, 2\)"):
        f.forward(kernels.ndarray((4, 2)), 0.0, 1.0, kernels.ndarray((4, 3)))
    with pytest.raises(ValueError, match="out has shape"):
        f.forward(kernels.ndarray((4, 3)), 0.0, 1.0, kernels.ndarray((5, 3)))
    h = f.forward(kernels.ndarray((4, 3)), 0.0, 1.0, kernels.ndarray((4, 3)))
    with pytest.raises(ValueError, match="grad_out has shape"):
        f.backward(h, kernels.ndarray((3, 3)))
    with pytest.raises(ValueError, match="grad_x has shape"):
        f.backward(h, kernels.ndarray((4, 3)), kernels.ndarray((3, 3)))
    with pytest.raises(ValueError, match="parameter vector"):
        f.load_params(np.zeros(7))


# ---- parameters in and out -----------------------------------------------------------------


def test_params_from_torch_state(ti64):
    """A NumPy-built state dict with nn.Sequential's keys maps onto the flat layout, and the
    field then computes that network."""
    depth, width = 3, 16
    rng = np.random.default_rng(2)
    state, mats = {}, []
    for k, (fin, fout) in enumerate(layer_sizes(depth, width)):
        w, b = rng.normal(size=(fout, fin)), rng.normal(size=fout)
        state[f"net.{2 * k}.weight"], state[f"net.{2 * k}.bias"] = w, b
        mats.append((w, b))
    flat = params_from_torch_state(dict(reversed(list(state.items()))))  # key order must not matter
    assert flat.shape == (num_params(depth, width),)
    for (w, b), (w2, b2) in zip(mats, np_layers(flat, depth, width)):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    f = MLPField(depth=depth, width=width)
    f.load_params(flat)
    x = points(9, seed=1)
    h = np.concatenate([x, np.full((9, 1), 0.2), np.full((9, 1), -1.0)], 1)
    for k, (w, b) in enumerate(mats):
        h = h @ w.T + b
        h = np.maximum(h, 0) if k < depth else h
    np.testing.assert_allclose(f.evaluate(x, 0.2, -1.0), h, rtol=1e-12, atol=1e-12)
    bad = dict(state)
    bad["net.2.weight"] = np.zeros((16, 15))
    with pytest.raises(ValueError, match="net.2"):
        params_from_torch_state(bad)
    missing = {k: v for k, v in state.items() if k != "net.4.bias"}
    with pytest.raises(ValueError, match="net.4|4.bias"):
        params_from_torch_state(missing)


def test_save_and_load_params(ti32, tmp_path):
    f = MLPField(depth=3, width=16, seed=1)
    x = points(11)
    st = f.state()
    np.savez(tmp_path / "field.npz", **st)
    g = MLPField(depth=3, width=16, seed=99)
    assert not np.allclose(g.evaluate(x, 0.0, 1.0), f.evaluate(x, 0.0, 1.0))
    g.load_params(np.load(tmp_path / "field.npz")["params"])
    np.testing.assert_array_equal(g.evaluate(x, 0.0, 1.0), f.evaluate(x, 0.0, 1.0))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_backward_odd_width_across_chunks(ti64, layout):
    """Width 10 (register blocks that are not the preferred ones) and 2,051 points (more than
    one weight-gradient chunk on either family, a ragged last point block): FD over every
    parameter, and a second evaluation on the same tape after a forward without one."""
    depth, width, n = 2, 10, 2051
    f = MLPField(depth=depth, width=width, seed=6, layout=layout)
    rng = np.random.default_rng(12)
    p = f.params.to_numpy() + rng.normal(0, 0.05, f.num_params)
    f.load_params(p)
    x, g = points(n, seed=13), rng.normal(size=(n, 3))
    h, out = run_forward(f, x, 0.4, -1.0)
    np.testing.assert_allclose(out, np_forward(p, x, 0.4, -1.0, depth, width), rtol=1e-12, atol=1e-12)
    run_forward(f, points(7, seed=1), 0.0, 1.0, save=False)  # scratch reuse must not touch the tape
    f.zero_grad()
    grads, gx = run_backward(f, h, g)
    np.testing.assert_allclose(grads, fd_param_grad(p, x, 0.4, -1.0, g, depth, width), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(gx, fd_input_grad(p, x, 0.4, -1.0, g, depth, width), rtol=1e-6, atol=1e-8)
