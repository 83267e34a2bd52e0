"""Monte Carlo studies at scale: a sharded, chunked, vmapped study runner and the paper's Figs. 5 and 6.

The runner
----------
:func:`run` evaluates a pipeline ``pipeline(key, *args) -> pytree`` over many PRNG keys (and per-trial
arguments) as **one** compiled program: the pipeline is ``jax.vmap``-ed over a chunk of trials and
``jax.jit``-ed with the chunk sharded over every JAX device (``jax.sharding.NamedSharding`` on a 1-D mesh
``("trials",)`` of ``jax.devices()``, so under ``jax.distributed`` the trials spread over every host's
devices too). Chunks are sized to memory (a bound on the bytes one trial needs, from its jaxpr, against a
fraction of the device memory), the last chunk is padded so nothing recompiles, and a ``tqdm`` bar shows
progress. Pipelines must not raise on numerical failure: call the solvers with ``throw=False`` and return
their ``result`` (a :class:`~sfm_jax.RESULTS` item or its integer code); :class:`Table` turns the codes into
the member names, so failures are counted, not raised.

On one CPU a single device is the right choice: jaxlib's LAPACK kernels already spread a vmapped batch over
the cores. Forcing several host devices (``--xla_force_host_platform_device_count=N`` with N at least the
number of CPUs) makes jaxlib 0.10.2 deadlock in those kernels; if you need it, set ``PJRT_NPROC`` to at least
2 N before JAX starts (``benchmarks/README.md`` has the details).

The output is the pipeline's pytree with every leaf a NumPy array with a leading trial axis, which
:meth:`Table.from_arrays` turns into a table (no pandas needed): :meth:`Table.to_csv`,
:meth:`Table.to_json`, :meth:`Table.to_markdown` (also ``str(table)``); :meth:`Table.to_pandas` and
:meth:`Table.from_pandas` convert to and from a ``pandas.DataFrame`` when pandas is installed.

Several hosts
-------------
Under ``jax.distributed`` (one process per host or per GPU, ``jax.distributed.initialize()`` called first)
:func:`run` shards every chunk over the devices of all processes and gathers the outputs, so every process
returns the same full result. Only process 0 should write files: guard writes with
``jax.process_index() == 0`` (:func:`demo` and the ``sfm-jax study`` / ``demo`` commands do). See the docs
page "Studies on many hosts" for a SLURM example.

The paper's studies (Poelman & Kanade 1997, section 6)
------------------------------------------------------
* :func:`fig5`: rotation, shape, X-Y offset and Z offset errors (section 6.2) against object depth for
  orthographic, scaled orthographic and paraperspective factorization, paraperspective followed by
  perspective refinement, and refinement started from the true solution (section 6.3), 2 px noise.
* :func:`fig6`: paraperspective errors against depth for noise of 0 to 4 px (section 6.4).
* :func:`demo`: the main job (``make demo``): a small Fig. 5 study in under a minute, with the table and
  the CSV (and a Fig. 5-like PNG when given ``plot=sfm_jax.plotting.fig5``). Studies return data;
  :mod:`sfm_jax.plotting` draws it.

Both figure functions return one row per trial and method (a :class:`Table`); :func:`summarize` averages
them per method and depth (over the successful trials), as the paper's figures do.
"""

from ._paper import ERRORS as ERRORS
from ._paper import METHODS as METHODS
from ._paper import demo as demo
from ._paper import fig5 as fig5
from ._paper import fig6 as fig6
from ._paper import summarize as summarize
from ._paper import trial_pipeline as trial_pipeline
from ._runner import run as run
from ._runner import trial_keys as trial_keys
from ._table import Table as Table
from ._table import result_names as result_names

__all__ = [
    "ERRORS",
    "METHODS",
    "demo",
    "fig5",
    "fig6",
    "summarize",
    "trial_pipeline",
    "run",
    "trial_keys",
    "Table",
    "result_names",
]
