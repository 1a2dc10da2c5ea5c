"""Numerical building blocks that forces and user code can share.

- [`jaxparticles.numerics.safe_norm`][] and [`jaxparticles.numerics.safe_unit`][]: a norm and
  a direction whose values and derivatives stay finite at zero (coincident particles,
  zero-length springs).
- [`jaxparticles.numerics.PairIncidence`][]: each particle's pairs as gather tables, how
  [`jaxparticles.Springs`][] adds its pair forces into the particles without a scatter.
"""

from ._forces.incidence import PairIncidence as PairIncidence
from ._numerics import safe_norm as safe_norm, safe_unit as safe_unit
