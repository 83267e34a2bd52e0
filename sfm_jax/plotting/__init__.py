"""Plotting with matplotlib: the paper's study figures and views of reconstructions.

* Studies (Poelman & Kanade 1997, Figs. 5 and 6): :func:`fig5`, :func:`fig6` (``_studies.py``).
* Reconstructions: top and side views of the points with the camera path, rotation angles per frame
  (like the paper's Fig. 9) (``_reconstruction.py``).

Only imports matplotlib when a plotting function is first used.
"""

import importlib

_SUBMODULES = ("_studies", "_reconstruction")


def _public_names():
    names = {}
    for sub in _SUBMODULES:
        try:
            module = importlib.import_module(f".{sub}", __name__)
        except ModuleNotFoundError as err:  # a submodule not written yet
            if err.name != f"{__name__}.{sub}":
                raise
            continue
        for name in getattr(module, "__all__", ()):
            names[name] = module
    return names


def __getattr__(name):
    names = _public_names()
    if name in names:
        return getattr(names[name], name)
    raise AttributeError(f"module 'sfm_jax.plotting' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_public_names()))
