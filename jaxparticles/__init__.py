"""jaxparticles: a differentiable particle engine in JAX.

Point masses in phase space, forces derived from energies with `jax.grad`, diffrax solvers,
and everything a pure function of pytrees, so `jax.jit`, `jax.vmap` and `jax.grad` pass through
a whole simulation.
"""

from . import _xla

_xla.apply()  # XLA:CPU flags for speed, before JAX starts; see jaxparticles.show_config()

from ._colliders.base import (
    AbstractCollider as AbstractCollider,
    Contact as Contact,
    damping_for_restitution as damping_for_restitution,
    restitution_for_damping as restitution_for_damping,
)
from ._colliders.shapes import Box as Box, Plane as Plane, SDF as SDF, Sphere as Sphere
from ._batch import sharded_map as sharded_map
from ._hosts import initialize_hosts as initialize_hosts
from ._config import show_config as show_config
from ._contact_model import (
    AbstractContactModel as AbstractContactModel,
    ExactImpacts as ExactImpacts,
    HardContact as HardContact,
    SoftContact as SoftContact,
)
from ._example_data import example_data as example_data
from ._export import export_npz as export_npz, export_vtk as export_vtk
from ._links import links as links
from ._fit import FitResult as FitResult, fit as fit, trainable as trainable
from ._lbfgs import LBFGS as LBFGS, LBFGSState as LBFGSState
from ._least_squares import fit_least_squares as fit_least_squares
from ._uncertainty import (
    Direction as Direction,
    Profile as Profile,
    Uncertainty as Uncertainty,
    standard_errors as standard_errors,
    uncertainty as uncertainty,
)
from ._residuals import (
    TrajectoryResiduals as TrajectoryResiduals,
    residuals as residuals,
    trajectory_residuals as trajectory_residuals,
)
from ._observations import (
    Observations as Observations,
    squared_error as squared_error,
    trajectory_loss as trajectory_loss,
)
from ._forces.base import (
    AbstractDirectForce as AbstractDirectForce,
    AbstractDissipation as AbstractDissipation,
    AbstractForce as AbstractForce,
    AbstractGridInteraction as AbstractGridInteraction,
    AbstractPairInteraction as AbstractPairInteraction,
    AbstractPotential as AbstractPotential,
)
from ._forces.contact import SoftSpheres as SoftSpheres
from ._forces.constraint import Coincidence as Coincidence, Constraint as Constraint, Distance as Distance
from ._forces.constraint import AbstractRowBehaviour as AbstractRowBehaviour
from ._forces.cloth import BendCondition as BendCondition, ShearCondition as ShearCondition
from ._forces.cloth import StretchCondition as StretchCondition, dihedral_angle as dihedral_angle
from ._forces.cloth import hinges as mesh_hinges  # noqa: F401 (re-exported under its public name)
from ._forces.self_collision import SelfCollision as SelfCollision, self_collision_neighbors as self_collision_neighbors
from ._constraints import HardConstraint as HardConstraint
from ._forces.drag import Drag as Drag
from ._forces.field import ForceField as ForceField, Potential as Potential
from ._forces.mouse import MouseSpring as MouseSpring
from ._forces.gravity import Gravity as Gravity
from ._forces.grid_springs import GridSprings as GridSprings
from ._forces.springs import Springs as Springs
from ._neighbors import NeighborList as NeighborList, neighbor_list as neighbor_list
from ._particles import Particles as Particles, kinetic_energy as kinetic_energy
from ._simulate import (
    simulate as simulate,
    simulate_exact as simulate_exact,
    simulate_rebuilding as simulate_rebuilding,
)
from ._solver.hard_contact import HardContactEuler as HardContactEuler
from ._solver.implicit import ImplicitEuler as ImplicitEuler, ImplicitMidpoint as ImplicitMidpoint
from ._solver.projected import ProjectedSolver as ProjectedSolver
from ._solver.symplectic_euler import SymplecticEuler as SymplecticEuler
from ._solver.velocity_verlet import VelocityVerlet as VelocityVerlet
from ._serialisation import load as load, save as save, saved_header as saved_header
from ._system import System as System
from ._vector_field import VectorField as VectorField
from ._trajectory import Trajectory as Trajectory
from . import numerics as numerics
from . import scenes as scenes

__version__ = "0.1.0"
