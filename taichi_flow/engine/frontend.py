"""A cheaper Taichi front end: source-position messages built once per source span.

Taichi 1.7 turns a kernel's Python AST into its IR on every first call of a kernel variant in a
process, offline cache or not (the cache keys the compiled code by that IR). For every AST node
it visits it formats a source-position message (file, line, the line's text with a ``^^^``
marker, wrapped by ``textwrap``) for the node's debug info. The engine's kernels inline small
``ti.func`` helpers into unrolled static loops, so the same source spans are visited thousands
of times, and that formatting is a large part of the front end's time, which every new process
pays even when the offline cache is warm (the figures: BENCHMARKS.md, "Step cost: the parts";
docs/history.md, "Notes moved out of the code").

``install()`` wraps ``ASTTransformerContext.get_pos_info`` with a cache keyed by everything the
message is made of (the file, the function, its line offset and indent, the node's type and
span, and the source lines of the span), so each distinct message is formatted once and the
result is the same string. It also keeps each function's source lines (Taichi reads and
tokenizes a ``ti.func``'s source file again at every call site it inlines). It uses an internal of Taichi 1.7 and does nothing under another
Taichi version or when that internal is missing; ``TAICHI_FLOW_FAST_FRONTEND=0`` turns it off.
"""

from __future__ import annotations

import os

import taichi as ti

_installed = False


def install() -> bool:
    """Wrap Taichi's get_pos_info with a cache (once per process). True when active."""
    global _installed
    if _installed:
        return True
    if os.environ.get("TAICHI_FLOW_FAST_FRONTEND", "1") == "0" or tuple(ti.__version__[:2]) != (1, 7):
        return False
    try:
        from taichi.lang.ast.ast_transformer_utils import ASTTransformerContext as ctx_cls

        original = ctx_cls.get_pos_info
    except (ImportError, AttributeError):
        return False
    cache: dict = {}

    def get_pos_info(self, node):
        try:
            lo, hi = node.lineno, node.end_lineno
            body = getattr(node, "body", None)
            first_body = body[0].lineno if isinstance(body, list) and body and hasattr(body[0], "lineno") else None
            key = (
                self.file,
                self.func.func.__name__,
                self.lineno_offset,
                self.indent,
                type(node).__name__,
                lo,
                hi,
                node.col_offset,
                node.end_col_offset,
                first_body,
                tuple(self.src[lo - 1 : hi]),
            )
        except (AttributeError, TypeError, IndexError):
            return original(self, node)
        msg = cache.get(key)
        if msg is None:
            msg = cache[key] = original(self, node)
        return msg

    ctx_cls.get_pos_info = get_pos_info
    try:
        from taichi.lang import kernel_impl

        read_lines = kernel_impl.getsourcelines
    except (ImportError, AttributeError):
        read_lines = None
    if read_lines is not None:
        sources: dict = {}

        def getsourcelines(obj):
            code = getattr(obj, "__code__", None)
            if code is None:
                return read_lines(obj)
            hit = sources.get(code)
            if hit is None:
                hit = sources[code] = read_lines(obj)
            return list(hit[0]), hit[1]

        kernel_impl.getsourcelines = getsourcelines
    _installed = True
    return True
