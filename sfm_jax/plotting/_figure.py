"""The figure class of :mod:`sfm_jax.plotting`: a matplotlib ``Figure`` that Jupyter displays.

The plotting functions build figures without pyplot (no global state, nothing leaks in loops, no GUI
window). A bare ``matplotlib.figure.Figure`` shows in Jupyter only once the inline backend has been set
up by some pyplot call, and otherwise prints as ``<Figure size 1000x750 with 4 Axes>``. This subclass
adds ``_repr_png_``, so that a returned figure renders as an image in any IPython front end; when the
inline backend's own formatter is active it takes precedence and the figure still shows once.
"""

from __future__ import annotations

import functools
import io


@functools.cache
def _figure_class():
    from matplotlib.figure import Figure

    class NotebookFigure(Figure):
        """A ``matplotlib.figure.Figure`` with ``_repr_png_`` (rendered by Agg, tight bounding box)."""

        def _repr_png_(self):
            import matplotlib

            buf = io.BytesIO()
            self.savefig(buf, format="png", dpi=matplotlib.rcParams["figure.dpi"], bbox_inches="tight")
            return buf.getvalue()

    return NotebookFigure


def new_figure(**kwargs):
    """A new figure (``matplotlib.figure.Figure`` arguments) that displays itself in Jupyter."""
    return _figure_class()(**kwargs)
