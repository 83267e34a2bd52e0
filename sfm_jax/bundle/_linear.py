"""Linearisation over observation lists, the reduced camera system and its solution (re-exports).

Parameters: per camera a rotation increment ``delta`` (3, ``R <- exp([delta]_x) R``), the translation
``T`` (3) and its free per-camera intrinsics; one block of free shared intrinsics; per point ``s`` (3).
Camera coordinates ``X_i = R_c s_p + T_c`` for observation ``i = (c, p)``.

Per observation the residual pair ``r_i`` (robust rescaling included) is differentiated by forward mode
with respect to ``X_i`` (``A_i = dr/dX``, 2 x 3) and to the free intrinsics; the rigid-motion chain rule
gives the camera block ``Jc_i = [A_i [e_a x q_i]_a | A_i | dr/dk]`` (``q_i = R_c s_p``, 2 x dc with
``dc = 6 + free per-camera intrinsics``), the point block ``Jp_i = A_i R_c`` (2 x 3) and the shared block
``Js_i`` (2 x ns). These small blocks are the whole linearisation (``2 (dc + 3 + ns)`` numbers per
observation); sums over cameras and points are segment sums (benchmarks/bundle_layouts.py measured them
against sorted and padded layouts on XLA:CPU).

Normal equations ``[[U, Ucs, W], [Ucs^T, Uss, Ws], [W^T, Ws^T, V]]``: eliminating the ``3 x 3`` point
blocks gives the reduced system over cameras and shared intrinsics,

    S = [[U, Ucs], [Ucs^T, Uss]] + damping - [W; Ws] V^{-1} [W; Ws]^T,

solved either directly (``"cholesky"``: ``S`` formed explicitly, camera-pair blocks from the pairs of
observations of each point, prepared once on the host; a dense Cholesky) or by preconditioned conjugate
gradients with ``S`` applied implicitly and a block-Jacobi preconditioner (``"pcg"``).

The code is split by concept: :mod:`._layout` (host-side index arrays), :mod:`._blockops` (batched
small-block algebra), :mod:`._linearize` (residuals, Jacobian blocks, normal equations), :mod:`._reduced` (the
Schur complement, its direct solve and the point steps) and :mod:`._pcg` (conjugate gradients).
"""

from ._blockops import apply as apply
from ._blockops import apply_t as apply_t
from ._blockops import camera_gram as camera_gram
from ._blockops import mat_mul as mat_mul
from ._blockops import mat_mul_t as mat_mul_t
from ._blockops import mat_mul_t_sym as mat_mul_t_sym
from ._blockops import outer as outer
from ._blockops import outer_sym as outer_sym
from ._blockops import pad_rows as pad_rows
from ._blockops import unpack_sym as unpack_sym
from ._layout import Layout as Layout
from ._linearize import Blocks as Blocks
from ._linearize import Normal as Normal
from ._linearize import Spec as Spec
from ._linearize import camera_coords as camera_coords
from ._linearize import damping as damping
from ._linearize import half_cost as half_cost
from ._linearize import intrinsics_per_obs as intrinsics_per_obs
from ._linearize import linearize as linearize
from ._linearize import normal_equations as normal_equations
from ._linearize import residuals as residuals
from ._pcg import pcg_solve as pcg_solve
from ._reduced import PAIR_CHUNK as PAIR_CHUNK
from ._reduced import back_substitute as back_substitute
from ._reduced import camera_step_residual as camera_step_residual
from ._reduced import dense_solve as dense_solve
from ._reduced import model_decrease as model_decrease
from ._reduced import point_inverse as point_inverse
from ._reduced import reduced_matrix as reduced_matrix
from ._reduced import reduced_rhs as reduced_rhs
from ._reduced import reduced_system as reduced_system
from ._reduced import solve as solve
