"""Fields: f(x, t, d) -> displacement over one frame interval. See ``base.Field``."""
from .base import Field  # noqa: F401


def make_field(config: dict, seed: int = 0) -> "Field":
    """Build a field from its ``config()`` dict (``kind`` selects the class)."""
    kind = config.get("kind", "mlp")
    if kind == "mlp":
        from .mlp import MLPField
        return MLPField.from_config(config, seed=seed)
    if kind == "grid":
        from .grid import GridField
        return GridField.from_config(config, seed=seed)
    raise ValueError(f"unknown field kind {kind!r} (expected 'mlp' or 'grid')")
