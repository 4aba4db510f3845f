"""A finished run read back: ``run`` (``load_run``, ``Run``; a chunked run read back as one field,
``ChunkedField``), ``export`` (pseudo-labels and other formats)."""

__all__ = ["run", "export"]
