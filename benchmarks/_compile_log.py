"""The preamble of the benchmarks' child processes: float64, and XLA compilations counted as they happen.

Prepended to a child's code (``python -c PREAMBLE + code``); ``compiles`` then holds ``(name, seconds)``
for every XLA compilation since it was last cleared, from jax's compile log. Other log records go no
further than ``warnings`` level on the root handlers.
"""

PREAMBLE = r"""
import json, logging, re, sys, time
import jax
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_log_compiles", True)
import numpy as np
import sfm_jax as sj

compiles = []


class _Count(logging.Handler):
    def emit(self, record):
        m = re.search(r"Finished XLA compilation of (.*) in ([0-9.e-]+) s", record.getMessage())
        if m:
            compiles.append((m.group(1)[:80], float(m.group(2))))


logging.getLogger("jax").addHandler(_Count())
logging.getLogger("jax").setLevel(logging.DEBUG)
"""
