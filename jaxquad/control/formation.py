"""A formation: N drones, each under its own state-feedback controller (Sec. 4) on its own path, coupled to its
neighbours on a communication graph through its virtual control (jaxquad.control.coupling; docs/model.md section 13).

The drones are a leading axis of the gains, the nominal models, the references and the measurements, and every
drone's law is one vmap over it. What drone i needs of its neighbours j (a_ij > 0):

* their measured positions and velocities, for e_j and e_j' (every feed-forward);
* feedforward = "exact": also their thrust accelerations T_j = (f_j / m_j) R_j e3 and the rates T_j', communicated.
  Then e_j'' = T_j - T_r,j and e_j''' = T_j' - T_r,j' (T_r,j the same of j's reference), and drone i's omega_d and
  omega_d' are the derivatives of its R_d along the nominal motion of the whole formation. T_j' takes f_j', which
  takes T_k of j's neighbours: the law is evaluated in three rounds (thrusts, thrust rates, the full law);
* feedforward = "states": nothing more; drone i takes its neighbours' errors as moving at constant velocity
  (e_j'' = e_j''' = 0) in its feed-forward. One round, and only states cross the graph.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.control.base import ControlArgs, Controller
from jaxquad.control.coupling import Coupling
from jaxquad.control.state_feedback import StateFeedback, StateFeedbackLaw
from jaxquad.core.errors import JaxquadError
from jaxquad.core.so3 import skew
from jaxquad.model.dynamics import E3, PlantState
from jaxquad.model.initial_conditions import BatchSpec, perturb, unit_offsets
from jaxquad.model.reference import ReferenceState, reference_state
from jaxquad.model.sensors import Measurement

Array = jax.Array

FEEDFORWARDS = ("exact", "states")
"""What a drone's feed-forward knows of its neighbours (module docstring)."""
GRAPHS = ("none", "ring", "complete")
"""The named communication graphs of [formation] graph."""


def adjacency(n: int, graph: str | None = None, edges=None) -> np.ndarray:
    """The symmetric 0/1 adjacency matrix (n, n) of a named graph or of undirected edges [[i, j], ...] (0-based).

    Raises:
        JaxquadError: an unknown graph name, an edge that is not two distinct drone indices below n, or both given.
    """
    if (graph is None) == (edges is None):
        raise JaxquadError("give either a named graph or a list of edges, not both")
    A = np.zeros((n, n))
    if edges is not None:
        if not isinstance(edges, list | tuple):
            raise JaxquadError(f"edges = {edges!r} must be a list of pairs [[i, j], ...]")
        for edge in edges:
            if (
                not isinstance(edge, list | tuple)
                or len(edge) != 2
                or not all(isinstance(i, int) and not isinstance(i, bool) for i in edge)
            ):
                raise JaxquadError(f"edge {edge!r} must be a pair of drone indices [i, j]")
            i, j = edge
            if not (0 <= i < n and 0 <= j < n):
                raise JaxquadError(
                    f"edge {list(edge)} names a drone that does not exist: the formation has drones 0 to {n - 1}"
                )
            if i == j:
                raise JaxquadError(f"edge {list(edge)} joins drone {i} to itself; an edge joins two drones")
            A[i, j] = A[j, i] = 1.0
        return A
    if graph not in GRAPHS:
        raise JaxquadError(f"unknown graph {graph!r}; choose one of {GRAPHS}, or give edges = [[i, j], ...]")
    if graph == "complete":
        return np.ones((n, n)) - np.eye(n)
    if graph == "ring" and n > 1:
        for i in range(n):
            A[i, (i + 1) % n] = A[(i + 1) % n, i] = 1.0
    return A


def timed_per_drone(y: Measurement, drones: int) -> Measurement:
    """The formation's measurement with its time given per drone (as each drone's estimator stamps it), from one
    taken at one time for all (or already per drone)."""
    return Measurement(t=jnp.broadcast_to(y.t, (drones,)), rho=y.rho, nu=y.nu, R=y.R, omega=y.omega)


def thrust_acceleration(f: Array, R: Array, f_dot: Array, omega: Array, m: Array) -> tuple[Array, Array]:
    """(T, T') with T = (f / m) R e3, the acceleration the thrust gives (inertial, NED: rho'' = g e3 - T), and its
    rate with R' = R S(omega)."""
    e3 = E3.astype(R.dtype)
    return (f / m) * R @ e3, (f_dot / m) * R @ e3 + (f / m) * R @ (skew(omega) @ e3)


class FormationController(Controller):
    """N state-feedback drones coupled on a graph (module docstring). The ControlArgs (gains, models, references),
    measurements and states carry a leading drone axis; the law is every drone's StateFeedbackLaw, stacked."""

    drone: StateFeedback
    """Every drone's law (its saturation and integral action)."""
    A: Array
    """Adjacency of the communication graph (N, N), symmetric, zero diagonal."""
    feedforward: str = eqx.field(static=True, default="exact")
    """'exact' or 'states' (FEEDFORWARDS)."""

    def __check_init__(self):
        if self.feedforward not in FEEDFORWARDS:
            raise JaxquadError(f"unknown feedforward {self.feedforward!r}; choose one of {FEEDFORWARDS}")

    @property
    def drones(self) -> int:
        return int(self.A.shape[0])

    def init(self, args: ControlArgs, y: Measurement):
        return jax.vmap(self.drone.init)(args, timed_per_drone(y, self.drones))

    def couplings(self, args: ControlArgs, refs: ReferenceState, y: Measurement, c) -> Coupling:
        """Every drone's Coupling at one instant, from the measured states (and, feedforward = 'exact', the thrusts
        and their rates of two rounds of the law)."""
        A = self.A.astype(y.rho.dtype)
        e = refs.rho_r - y.rho
        e_dot = refs.rho_r_dot - jnp.einsum("nij,nj->ni", y.R, y.nu)
        zero = jnp.zeros_like(e)
        cp = Coupling(degree=jnp.sum(A, axis=1), n=A @ e, n_dot=A @ e_dot, n_ddot=zero, n_dddot=zero, R_r=refs.R_r)
        if self.feedforward == "states":
            return cp
        drone, m = self.drone, args.model.m
        ref_T = jax.vmap(thrust_acceleration)(refs.f_r, refs.R_r, refs.f_r_dot, refs.omega_r, m)

        def thrust(a, ref, y_, c_, cp_):
            return drone.thrust_at(a, drone.error_state(ref, y_, drone.integral_state(c_), cp_))[1]

        f = jnp.linalg.norm(jax.vmap(thrust)(args, refs, y, c, cp), axis=-1)
        T, _ = jax.vmap(thrust_acceleration)(f, y.R, jnp.zeros_like(f), y.omega, m)
        cp = Coupling(degree=cp.degree, n=cp.n, n_dot=cp.n_dot, n_ddot=A @ (T - ref_T[0]), n_dddot=zero, R_r=cp.R_r)
        f, f_dot = jax.vmap(drone.thrust_rate)(args, refs, y, c, cp)
        T, T_dot = jax.vmap(thrust_acceleration)(f, y.R, f_dot, y.omega, m)
        return Coupling(
            degree=cp.degree, n=cp.n, n_dot=cp.n_dot, n_ddot=cp.n_ddot, n_dddot=A @ (T_dot - ref_T[1]), R_r=cp.R_r
        )

    def law(self, args: ControlArgs, y: Measurement, c=None) -> StateFeedbackLaw:
        y = timed_per_drone(y, self.drones)
        refs = jax.vmap(lambda a, t: reference_state(a.reference.path, a.model, t))(args, y.t)
        cp = self.couplings(args, refs, y, c)
        return jax.vmap(self.drone.law_at)(args, refs, y, c, cp)

    def outputs(self, law):
        return jax.vmap(self.drone.outputs)(law)

    def state_rate(self, law, c):
        return jax.vmap(self.drone.state_rate)(law, c)

    def tracking_errors(self, law, y):
        return jax.vmap(self.drone.tracking_errors)(law, timed_per_drone(y, self.drones))


def sample_formation_states(nominal: PlantState, spec: BatchSpec) -> PlantState:
    """spec.size formations around nominal (a leading drone axis N): every drone of every member perturbed on its own
    (the offsets of sample_initial_states for spec.size * N members); leading axes (member, drone)."""
    n, dtype = nominal.rho.shape[0], nominal.rho.dtype
    offsets = unit_offsets(spec.seed, spec.size * n, dtype)
    offsets = offsets.reshape(spec.size, n, *offsets.shape[1:])
    spreads = jnp.asarray(spec.spreads, dtype)
    return jax.vmap(jax.vmap(perturb, (0, 0, None)), (None, 0, None))(nominal, offsets, spreads)
