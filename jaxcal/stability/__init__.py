"""Certified-stable radial distortion (Heller, Henrion, Pajdla, ACCV 2014; ``docs/stability.md``).

- :mod:`~jaxcal.stability.gram`: Markov–Lukács map from Gram matrices (Clarabel svec) to
  polynomials non-negative on an interval.
- :mod:`~jaxcal.stability.families`: radial parts of the camera models as ``(f, g)``.
- :mod:`~jaxcal.stability.constraints`: the shape-constraint catalogue.
- :mod:`~jaxcal.stability.system`: constraints as Gram equalities (forced roots divided out).
- :mod:`~jaxcal.stability.diagnose`: the independent certificate (exact Sturm root counts).
- :mod:`~jaxcal.stability.map2d`: the certificate of the whole 2-D map with tangential, prism
  and tilt terms (no fold, injective, the image covered; Bernstein subdivision).
- :mod:`~jaxcal.stability.radius`: choosing ``r̄`` (image corners, field of view).
- :mod:`~jaxcal.stability.warm_start`: the Clarabel QP with PSD cones.
- :mod:`~jaxcal.stability.global_warm`: its bilinear case solved globally by moment relaxation
  (:mod:`jaxcal.polyopt`), with the certificate.
- :mod:`~jaxcal.stability.refine`: the constrained refinement (augmented Lagrangian over the Gram
  entries, inverse barrier, LM inner solves; jitted).
- :mod:`~jaxcal.stability.pipeline`: :func:`calibrate_stable`, the whole pipeline.

The certificate, the warm start and the r̄ choice are host-side (numpy, Clarabel, exact
rationals); the refinement is traced.
"""

from jaxcal.stability.constraints import (
    CONSTRAINT_NAMES,
    DEFAULT_CONSTRAINTS,
    constraint_polynomial,
    expand,
    is_bilinear,
)
from jaxcal.stability.diagnose import ConstraintCheck, Diagnosis, check_constraint, diagnose
from jaxcal.stability.families import (
    MODEL_NAMES,
    RadialFamily,
    radial_coefficients,
    radial_family,
    radial_polynomials,
)
from jaxcal.stability.gram import MarkovLukacs, gram_polynomial, markov_lukacs, smat, svec
from jaxcal.stability.map2d import MapCertificate, certify_map, certify_map_on_image
from jaxcal.stability.radius import (
    RadiusResult,
    image_corners,
    invert_radial_map,
    radius_from_fov,
    radius_from_image,
)
from jaxcal.stability.system import ConstraintSystem, GramConstraint, build_system
from jaxcal.stability.warm_start import (
    CoveringWarmStart,
    GramBlocks,
    NonnegativityCertificate,
    WarmStart,
    design_matrix,
    nonnegativity_certificate,
    warm_start,
    warm_start_covering_image,
)

__all__ = [
    "CONSTRAINT_NAMES",
    "DEFAULT_CONSTRAINTS",
    "MODEL_NAMES",
    "ConstraintCheck",
    "ConstraintSystem",
    "Diagnosis",
    "GramBlocks",
    "GramConstraint",
    "MapCertificate",
    "MarkovLukacs",
    "NonnegativityCertificate",
    "RadialFamily",
    "RadiusResult",
    "CoveringWarmStart",
    "WarmStart",
    "build_system",
    "certify_map",
    "certify_map_on_image",
    "check_constraint",
    "constraint_polynomial",
    "design_matrix",
    "diagnose",
    "expand",
    "gram_polynomial",
    "image_corners",
    "invert_radial_map",
    "is_bilinear",
    "markov_lukacs",
    "nonnegativity_certificate",
    "radial_coefficients",
    "radial_family",
    "radial_polynomials",
    "radius_from_fov",
    "radius_from_image",
    "smat",
    "svec",
    "warm_start",
    "warm_start_covering_image",
]

from jaxcal.stability.pipeline import calibrate_stable  # noqa: E402
from jaxcal.stability.refine import ALOptions, refine_stable  # noqa: E402

__all__ += ["ALOptions", "calibrate_stable", "refine_stable"]
