"""Fields: f(x, t, d) -> displacement over one frame interval. See ``base.Field``."""

from taichi_flow.engine.fields.base import Field  # noqa: F401


def make_field(config: dict, seed: int = 0, *, frames=None, state=None) -> "Field":
    """Build a field from its ``config()`` dict (``kind`` selects the class).

    frames: the observed clouds in model units (list of (N_i, 3) NumPy arrays) for fields whose
    layout depends on the data (the grid field stores cells only where the sequence has points);
    state: the arrays of a saved ``field.state()`` (field.npz) to rebuild such a field exactly.
    """
    kind = config.get("kind", "mlp")
    if kind == "mlp":
        from taichi_flow.engine.fields.mlp import MLPField

        return MLPField.from_config(config, seed=seed)
    if kind == "grid":
        from taichi_flow.engine.fields.grid import GridField

        return GridField.from_config(config, seed=seed, frames=frames, state=state)
    raise ValueError(f"unknown field kind {kind!r} (expected 'mlp' or 'grid')")
