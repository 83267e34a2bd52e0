"""``python -m sfm_jax``: the command line (see :mod:`sfm_jax.cli`)."""

from .cli import main

raise SystemExit(main())
