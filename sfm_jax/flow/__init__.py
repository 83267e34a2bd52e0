"""Planar structure and motion from optical flow under perspective projection (Kanatani 1987).

K. Kanatani, "Structure and Motion from Optical Flow under Perspective Projection", CVGIP 38, 1987.

Conventions (Kanatani's, Fig. 1; independent of the rest of sfm_jax): the image plane is z = 0 and the
viewpoint is (0, 0, -f), so a scene point (X, Y, Z) projects to x = f X / (f + Z), y = f Y / (f + Z)
(eq. 2.1). A planar patch z = p x + q y + r translates with velocity (a, b, c) at its point (0, 0, r) and
rotates with omega = (omega_1, omega_2, omega_3) rad/s about that point (eq. A.3). Its flow is
quadratic in the image coordinates with eight *flow parameters* u0, v0, A, B, C, D, E, F (eqs. 2.2,
2.3); r is never determined by the flow, so the translation is reported as (a, b, c) / (f + r).

Pipeline:

* forward model: :func:`flow_parameters` (eqs. 2.3, 2.4, 2.5), :func:`flow_field` (eq. 2.2),
  :func:`image_velocity` (Appendix A, an independent 3-D route), :func:`flow_parameters_from_motion`;
* fitting: :func:`fit` (least squares, eq. 2.6, with the residual M as the planarity criterion),
  :func:`grow_region` and :func:`segment` (region growing into planar patches, section 2);
* invariants: :func:`invariants` (U0, T, R, S, K, eq. 3.6), :func:`rotate`, :func:`rotate_invariants`
  (eqs. 3.4-3.7);
* one patch: :func:`pseudo_orthographic` (Theorem 1), :func:`recover` (Lemma 1, Theorem 2: both
  solutions), :func:`bounds` (eq. 5.13);
* several patches: :func:`adjacency` (Lemmas 2, 3), :func:`relative_depth` (Lemma 4),
  :func:`rigid_interpretation` (section 6, Theorem 3);
* sensitivity: :func:`covariance` (first order, by autodiff through fit and recovery).

Everything is jittable, vmappable and differentiable; numerical outcomes are reported in ``result``
fields (:class:`sfm_jax.RESULTS`), never as NaN marked successful.
"""

from ._adjacency import Adjacency as Adjacency
from ._adjacency import adjacency as adjacency
from ._adjacency import relative_depth as relative_depth
from ._covariance import MotionCovariance as MotionCovariance
from ._covariance import covariance as covariance
from ._estimate import FlowEstimate as FlowEstimate
from ._estimate import estimate as estimate  # dense LK flow from two images
from ._fit import FlowFit as FlowFit
from ._fit import fit as fit
from ._forward import flow_field as flow_field
from ._forward import flow_parameters as flow_parameters
from ._forward import flow_parameters_from_motion as flow_parameters_from_motion
from ._forward import image_velocity as image_velocity
from ._invariants import Invariants as Invariants
from ._invariants import flow_parameters_from_invariants as flow_parameters_from_invariants
from ._invariants import invariants as invariants
from ._invariants import rotate as rotate
from ._invariants import rotate_invariants as rotate_invariants
from ._recover import Bounds as Bounds
from ._recover import bounds as bounds
from ._recover import cubic_middle_root as cubic_middle_root
from ._recover import pseudo_orthographic as pseudo_orthographic
from ._recover import recover as recover
from ._rigid import RigidInterpretation as RigidInterpretation
from ._rigid import rigid_interpretation as rigid_interpretation
from ._segment import Segmentation as Segmentation
from ._segment import grow_region as grow_region
from ._segment import segment as segment
from ._types import FlowParameters as FlowParameters
from ._types import PlanarMotion as PlanarMotion

__all__ = [
    "Adjacency",
    "adjacency",
    "relative_depth",
    "MotionCovariance",
    "covariance",
    "FlowEstimate",
    "estimate",
    "FlowFit",
    "fit",
    "flow_field",
    "flow_parameters",
    "flow_parameters_from_motion",
    "image_velocity",
    "Invariants",
    "flow_parameters_from_invariants",
    "invariants",
    "rotate",
    "rotate_invariants",
    "Bounds",
    "bounds",
    "cubic_middle_root",
    "pseudo_orthographic",
    "recover",
    "RigidInterpretation",
    "rigid_interpretation",
    "Segmentation",
    "grow_region",
    "segment",
    "FlowParameters",
    "PlanarMotion",
]
