"""The fit of a plant to flight logs by prediction error over short windows (multiple shooting), Levenberg-Marquardt
on the parameters and every window's start state at once (docs/identification.md).

Each window of L samples starts from a state of its own (position, velocity, attitude, rate and, with a motor lag,
the rotor speeds), guessed from the log and fitted beside the plant: an open-loop replay of a whole unstable flight
diverges, a window's does not, and a start fitted rather than read keeps the measurement noise of the start out of
the prediction. The plant is stepped under the logged commands (zero-order hold, RK4), and every sample of the window
is compared with what was measured, each residual divided by its signal's noise sigma. The windows are one vmapped
batch.

The Jacobian is block-arrow: columns of the parameters u (dense) and of each window's start (its own rows). The
Gauss-Newton step is solved by the Schur complement of the starts (a 16 x 16 system per window, then one p x p
system), which is what lets a minute of log at 200 Hz with a hundred windows fit in seconds. At the optimum that
reduced matrix is the Fisher information of u with the starts marginalised: its inverse is the covariance, its small
eigenvalues the directions the logs do not fix.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxquad.core import so3
from jaxquad.core.errors import JaxquadError
from jaxquad.core.parallel import sharded_vmap
from jaxquad.identification.log import FlightLog
from jaxquad.identification.parameters import PlantSpec
from jaxquad.model.dynamics import PlantState, plant_vector_field
from jaxquad.model.propulsion import speed_command
from jaxquad.model.sensors import specific_force
from jaxquad.sim.integrators import rk4_step
from jaxquad.sim.loop import project_plant

Array = jax.Array

SIGNALS = ("position", "attitude", "gyro", "accel", "flow", "altitude")
"""The measured groups a fit can use; the estimator's outputs are filtered (their errors correlated), so they serve
as start guesses only."""
DEFAULT_SIGNALS = ("position", "attitude", "gyro", "accel")
"""Those used unless --signals says otherwise (where the log has them)."""
NOISE_GUESS = {"position": 1e-3, "attitude": 1e-3, "gyro": 2e-3, "accel": 0.05, "flow": 0.05, "altitude": 0.01}
"""The sigmas of the first pass, before they are estimated from its residuals [the signal's unit]."""
NOISE_FLOOR = 1e-9
"""The least sigma an estimate may take (a noise-free simulated signal) [the signal's unit]."""
START_PRIOR = {"rho": 1.0, "nu": 1.0, "theta": 0.5, "omega": 1.0, "w": 300.0}
"""The spread of a window's start about its guess [m, m/s, rad, rad/s, rad/s]: a weak prior that only holds what no
signal sees (x, y and yaw without a pose)."""
STOP_DROP = 1e-3
"""The fit stops when an iteration lowers the cost (half the weighted sum of squares, chi^2 / 2) by less: a change of
chi^2 that moves no estimate by a noticeable fraction of its standard error."""
MAX_DELAY = 0.05
"""The longest command delay a fit of command_delay can reach [s]: each window carries the commands of that long
before it."""
UNIDENTIFIED = 0.1
"""A direction of u whose standard error exceeds it (10 % for a positive parameter) is reported as not identified."""


class Windows(eqx.Module):
    """W windows of L samples, stacked."""

    commands: Array
    """(W, H + L, 4): the command acting over each step (motor speeds [rad/s] or f, tau), after the H commands
    before the window (Model.history; at a segment's start its first row repeated)."""
    measured: dict
    """group -> (W, L, width) the measurements at the end of each step (attitude: (W, L, 3, 3) rotations)."""
    start: PlantState
    """(W, ...) each window's guessed start."""
    t0: Array
    """(W,) each window's start time [s]."""
    log: Array
    """(W,) the index of the log a window belongs to."""


def windows(
    logs: list[FlightLog], L: int, signals: tuple[str, ...], spec: PlantSpec, motors: bool, history: int = 0
) -> Windows:
    """The logs cut into windows of L steps inside each segment (the remainder of a segment dropped), each with the
    `history` commands before it, with start guesses: the pose, else the estimator's, the gyro's rate corrected by
    the starting sensor constants, the velocity from the differenced position (else the optical flow), and rotor
    speeds from the previous command.

    Raises:
        JaxquadError: a log shorter than one window.
    """
    cmds: list = []
    meas: dict[str, list] = {g: [] for g in signals}
    starts: list = []
    t0s: list = []
    which: list = []
    s0 = spec.start
    for li, log in enumerate(logs):
        dt = log.dt
        c = log.group("motors" if motors else "wrench")
        pos = (
            log.group("position")
            if "position" in log.groups
            else (log.group("est_position") if "est_position" in log.groups else None)
        )
        att_key = "attitude" if "attitude" in log.groups else "est_attitude" if "est_attitude" in log.groups else None
        R = np.asarray(so3.from_euler(*log.group(att_key).T)) if att_key else np.tile(np.eye(3), (len(log.t), 1, 1))
        if "gyro" in log.groups:
            omega = (log.group("gyro") - s0["gyro_bias"]) / s0["gyro_scale"]
        else:
            omega = np.zeros((len(log.t), 3))
        w_prev = c if motors else None  # the rotor speeds commanded by the row before a window's start
        measured = {g: R if g == "attitude" else log.group(g) for g in signals}
        height = log.group("altitude")[:, 0] if "altitude" in log.groups else None
        flow = log.group("flow") if "flow" in log.groups else None
        made = 0
        for a, b in log.segments:
            vel = None
            if pos is not None and b - a > 2:
                vel = np.einsum("nji,nj->ni", R[a:b], np.gradient(pos[a:b], dt, axis=0))
            for s in range(a, b - L, L):
                cmds.append(c[np.maximum(np.arange(s - history, s + L), a)])
                for g in signals:
                    meas[g].append(measured[g][s + 1 : s + L + 1])
                rho = pos[s] if pos is not None else np.zeros(3)
                if height is not None and pos is None:
                    rho = np.array([0.0, 0.0, -height[s]])
                nu = vel[s - a] if vel is not None else (flow[s] if flow is not None else np.zeros(3))
                w = w_prev[max(s - 1, a)] if w_prev is not None else None
                starts.append((rho, nu, R[s], omega[s], w))
                t0s.append(log.t[s])
                which.append(li)
                made += 1
        if not made:
            raise JaxquadError(
                f"log {log.name}: {len(log.t)} rows ({len(log.t) * log.dt:.3g} s), its longest stretch without a "
                f"skipped row {max(b - a for a, b in log.segments)}; a window needs {L + 1} rows ({L * log.dt:.3g} s): "
                "give a longer log or a shorter --window"
            )
    f64 = lambda v: jnp.asarray(np.asarray(v, dtype=np.float64))  # noqa: E731
    w0 = None
    if spec.lag:
        if starts[0][4] is not None:
            w0 = f64([s[4] for s in starts])
        else:  # wrench commands: the speeds the starting rotors are commanded by each window's first row
            p = spec.plant(spec.values(jnp.asarray(spec.u0())))
            prev = f64([cm[history] for cm in cmds])
            rotors = p.propulsion
            assert rotors is not None  # PlantSpec.plant always models the rotors
            w0 = jax.vmap(lambda u: speed_command(rotors, u[0], u[1:]))(prev)
    start = PlantState(
        rho=f64([s[0] for s in starts]),
        nu=f64([s[1] for s in starts]),
        R=f64([s[2] for s in starts]),
        omega=f64([s[3] for s in starts]),
        w=w0,
    )
    return Windows(
        commands=f64(cmds),
        measured={g: f64(v) for g, v in meas.items()},
        start=start,
        t0=f64(t0s),
        log=jnp.asarray(np.asarray(which, dtype=np.int32)),
    )


def start_size(spec: PlantSpec) -> int:
    """The coordinates of one window's start: delta rho, nu, theta, omega (and w with a lag)."""
    return 12 + 4 * spec.lag


def _start_state(spec: PlantSpec, guess: PlantState, eta: Array) -> PlantState:
    """A window's start: the guess moved by eta (in units of START_PRIOR), R by exp(theta) on the body side."""
    P = START_PRIOR
    return PlantState(
        rho=guess.rho + P["rho"] * eta[0:3],
        nu=guess.nu + P["nu"] * eta[3:6],
        R=guess.R @ so3.exp(P["theta"] * eta[6:9]),
        omega=guess.omega + P["omega"] * eta[9:12],
        w=None if guess.w is None else guess.w + P["w"] * eta[12:16],
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Model:
    """How a window is predicted: the plant spec, the signals, the command kind and the integrator."""

    spec: PlantSpec
    signals: tuple[str, ...]
    motors: bool
    """Commands are rotor speeds (else f, tau)."""
    dt: float
    substeps: int

    @property
    def history(self) -> int:
        """H: the commands before each window that a fitted command delay may reach (0 without one)."""
        return int(np.ceil(MAX_DELAY / self.dt)) + 1 if "command_delay" in self.spec.names else 0

    def delayed(self, d: Array, commands: Array) -> Array:
        """(L, 4): the commands as the rotors feel them, u(t - d) averaged over each step. With d = (n + a) dt that is
        (1 - a) c_{k-n} + a c_{k-n-1} (d up to MAX_DELAY; `commands` holds the H before the window first)."""
        H = self.history
        s = jnp.clip(d / self.dt, 0.0, H - 1.0)
        n = jnp.minimum(jnp.floor(s), H - 2.0)
        a = s - n
        L = commands.shape[0] - H
        i = (H - n).astype(jnp.int32)
        now = jax.lax.dynamic_slice_in_dim(commands, i, L)
        before = jax.lax.dynamic_slice_in_dim(commands, i - 1, L)
        return (1.0 - a) * now + a * before

    def predict(self, u: Array, guess: PlantState, eta: Array, commands: Array) -> tuple[dict, PlantState]:
        """(group -> (L, ...) predicted measurements, the states at the end of each step)."""
        v = self.spec.values(u)
        plant = self.spec.plant(v)
        if self.history:
            commands = self.delayed(v["command_delay"][0], commands)
        sensors = self.spec.sensors
        h = self.dt / self.substeps

        def wrench(cmd):
            return (None, None, cmd) if self.motors else (cmd[0], cmd[1:], None)

        def step(z, cmd):
            f, tau, w_c = wrench(cmd)
            field = lambda s, x: plant_vector_field(plant, x, f, tau, None, w_c)  # noqa: E731
            z = jax.lax.fori_loop(0, self.substeps, lambda i, x: project_plant(rk4_step(field, i * h, x, h)), z)
            out = {}
            if "position" in self.signals:
                out["position"] = z.rho
            if "attitude" in self.signals:
                out["attitude"] = z.R
            if "gyro" in self.signals:
                out["gyro"] = v["gyro_scale"] * z.omega + v["gyro_bias"]
            if "accel" in self.signals:
                out["accel"] = v["accel_scale"] * specific_force(plant, z, f, tau, None, w_c) + v["accel_bias"]
            if "flow" in self.signals:
                hgt, c = -z.rho[2], sensors.flow_rotation_gain
                flow = jnp.stack([z.nu[0] + c * z.omega[1] * hgt, z.nu[1] - c * z.omega[0] * hgt, z.nu[2]])
                out["flow"] = sensors.flow_gain * flow
            if "altitude" in self.signals:
                out["altitude"] = jnp.maximum(-z.rho[2], sensors.sonar_min)[None]
            return z, (out, z)

        z0 = _start_state(self.spec, guess, eta)
        _, (pred, states) = jax.lax.scan(step, z0, commands)
        return pred, states

    def errors(self, u: Array, guess: PlantState, eta: Array, commands: Array, measured: dict) -> dict:
        """group -> (L, 3 or 1) the raw prediction errors (attitude: the rotation vector log(R_meas^T R))."""
        pred, _ = self.predict(u, guess, eta, commands)
        out = {}
        for g in self.signals:
            if g == "attitude":
                out[g] = jax.vmap(lambda Rm, Rp: so3.log(Rm.T @ Rp))(measured[g], pred[g])
            else:
                out[g] = pred[g] - measured[g]
        return out

    def residuals(self, u, guess, eta, commands, measured, sigma: dict) -> Array:
        """The weighted residual vector of a window: errors / sigma, then the start's prior eta."""
        e = self.errors(u, guess, eta, commands, measured)
        return jnp.concatenate([(e[g] / sigma[g][None]).ravel() for g in self.signals] + [eta])


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What a fit found."""

    u: np.ndarray
    """The fitted coordinates."""
    eta: np.ndarray
    """(W, n_s) the windows' starts."""
    fisher: np.ndarray
    """(p, p) the Fisher information of u, the starts marginalised."""
    sigma: dict[str, np.ndarray]
    """group -> (width,) the estimated noise sigma of each channel [its unit]."""
    rms: dict[str, np.ndarray]
    """group -> (width,) the RMS prediction error per channel [its unit]."""
    errors: dict[str, np.ndarray]
    """group -> (W, L, width) the prediction errors at the fit [its unit]."""
    cost: float
    iterations: int
    converged: bool
    seconds: dict[str, float]
    """Where the time went: compile, the Jacobians, the solves."""


def fit(
    model: Model,
    data: Windows,
    sigma: dict[str, np.ndarray] | None = None,
    u0: np.ndarray | None = None,
    max_iterations: int = 60,
    passes: int = 2,
    fixed: bool = False,
    progress=None,
) -> FitResult:
    """Levenberg-Marquardt on (u, every window's start) (module docstring). Without `sigma` the noise is estimated:
    a first pass weighted by NOISE_GUESS, the sigmas re-estimated from its residuals, then `passes - 1` more from
    there. fixed: u stays at u0 and only the starts are fitted (a held-out log's prediction error). progress:
    called as progress(pass, iteration, cost, lambda) after each accepted step.

    Raises:
        JaxquadError: the logs lead the prediction to non-finite numbers at the start.
    """
    timings = {"compile": 0.0, "jacobians": 0.0, "solves": 0.0}
    spec = model.spec
    u = np.asarray(spec.u0() if u0 is None else u0, dtype=np.float64)
    W = data.commands.shape[0]
    ns = start_size(spec)
    eta = np.zeros((W, ns))
    widths = {g: data.measured[g].shape[-1] if g != "attitude" else 3 for g in model.signals}
    est = sigma is None
    sig = {
        g: np.full(widths[g], NOISE_GUESS[g]) if sigma is None else np.asarray(sigma[g], dtype=np.float64)
        for g in model.signals
    }
    p = 0 if fixed else u.size

    args = lambda: (data.start, data.commands, data.measured)  # noqa: E731
    t0 = time.perf_counter()
    normal, costs, err_fn = _programs(model, fixed, jnp.asarray(u), jnp.asarray(eta), *args(), sig)
    timings["compile"] += time.perf_counter() - t0

    iterations, converged, lam = 0, False, 1e-3
    for pass_ in range(passes if est else 1):
        cost = float(np.sum(costs(jnp.asarray(u), jnp.asarray(eta), *args(), sig)))
        if not np.isfinite(cost):
            raise JaxquadError(
                "the prediction from the logs' first guesses is not finite: check the commands' columns and units"
            )
        converged = False
        for _ in range(max_iterations):
            iterations += 1
            t0 = time.perf_counter()
            A, B, C, gu, gs = (np.asarray(a) for a in normal(jnp.asarray(u), jnp.asarray(eta), *args(), sig))
            timings["jacobians"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            while True:
                du, deta = _lm_step(A, B, C, gu, gs, lam, p)
                u_new, eta_new = (u + du if p else u), eta + deta
                new = float(np.sum(costs(jnp.asarray(u_new), jnp.asarray(eta_new), *args(), sig)))
                if np.isfinite(new) and new <= cost:
                    break
                lam *= 4.0
                if lam > 1e12:
                    break
            timings["solves"] += time.perf_counter() - t0
            if lam > 1e12:
                converged = True  # no step lowers the cost: a minimum to the solver's resolution
                break
            drop = cost - new
            if progress is not None:
                progress(pass_ + 1, iterations, new, lam)
            u, eta, cost = u_new, eta_new, new
            lam = max(lam / 3.0, 1e-12)
            if drop <= STOP_DROP:
                converged = True
                break
        e = err_fn(jnp.asarray(u), jnp.asarray(eta), *args())
        e = {g: np.asarray(e[g]).reshape(W, -1, widths[g]) for g in model.signals}
        rms = {g: np.sqrt(np.mean(e[g].reshape(-1, widths[g]) ** 2, axis=0)) for g in model.signals}
        if est:  # re-estimate each channel's sigma from the residuals (dof-corrected), then fit again
            n_res = sum(e[g].size for g in model.signals)
            correction = np.sqrt(n_res / max(n_res - (p + W * ns), 1))
            sig = {g: np.maximum(rms[g] * correction, NOISE_FLOOR) for g in model.signals}
    fisher = np.zeros((0, 0))
    if p:  # the Fisher information at the optimum, weighted by the last sigmas
        A, B, C, *_ = (np.asarray(a) for a in normal(jnp.asarray(u), jnp.asarray(eta), *args(), sig))
        fisher = _reduced(A, B, C, 0.0)
    return FitResult(
        u=u,
        eta=eta,
        fisher=fisher,
        sigma=sig,
        rms=rms,
        errors=e,
        cost=cost,
        iterations=iterations,
        converged=converged,
        seconds=timings,
    )


def _programs(model: Model, fixed: bool, *args):
    """The fit's three programs (normal equations, costs, errors per window) compiled for these arguments' shapes,
    once per model and shapes: a held-out log's nominal and identified predictions share them."""
    leaves, tree = jax.tree.flatten(args)
    shapes = tuple(jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a)) for a in leaves)
    return _compiled(model, fixed, shapes, tree)


@functools.lru_cache(maxsize=8)
def _compiled(model: Model, fixed: bool, shapes: tuple, tree):
    full = jax.tree.unflatten(tree, shapes)

    def res(uu, eta_w, guess, cmd, meas, s):
        return model.residuals(uu, guess, eta_w, cmd, meas, s)

    def window_normal(uu, eta_w, guess, cmd, meas, s):
        r = res(uu, eta_w, guess, cmd, meas, s)
        if fixed:
            Js = jax.jacfwd(lambda e: res(uu, e, guess, cmd, meas, s))(eta_w)
            Ju = jnp.zeros((r.size, 0))
        else:
            Ju, Js = jax.jacfwd(lambda a, e: res(a, e, guess, cmd, meas, s), argnums=(0, 1))(uu, eta_w)
        return Ju.T @ Ju, Ju.T @ Js, Js.T @ Js, Ju.T @ r, Js.T @ r

    def split(fn, axes):  # the windows shared out over the host's cores (jaxquad.core.parallel)
        return jax.jit(lambda *a: sharded_vmap(fn, a, axes))

    shared = (None, 0, 0, 0, 0, None)
    normal = split(window_normal, shared)
    costs = split(lambda uu, e, g, c, m, s: 0.5 * jnp.sum(res(uu, e, g, c, m, s) ** 2), shared)
    errors = split(lambda uu, e, g, c, m: model.errors(uu, g, e, c, m), shared[:5])
    return normal.lower(*full).compile(), costs.lower(*full).compile(), errors.lower(*full[:5]).compile()


def _damped(C, lam):
    """Each window's C with lam times its diagonal added (Marquardt's scaling)."""
    return C + lam * np.einsum("wii->wi", C)[:, :, None] * np.eye(C.shape[-1])


def _reduced(A, B, C, lam):
    """Sum over windows of A - B C^-1 B^T (C damped by lam): the parameters' system with the starts eliminated."""
    return np.sum(A - B @ np.linalg.solve(_damped(C, lam), np.swapaxes(B, 1, 2)), axis=0)


def _lm_step(A, B, C, gu, gs, lam, p):
    """The damped Gauss-Newton step (du, deta) by the Schur complement of the starts (Marquardt's diagonal
    scaling)."""
    Cd = _damped(C, lam)
    Cinv_gs = np.linalg.solve(Cd, gs[..., None])[..., 0]  # (W, ns)
    if not p:
        return np.zeros(0), -Cinv_gs
    S = _reduced(A, B, C, lam) + lam * np.diag(np.diag(np.sum(A, axis=0)))
    du = np.linalg.solve(S, -(np.sum(gu, axis=0) - np.einsum("wpk,wk->p", B, Cinv_gs)))
    deta = -np.linalg.solve(Cd, (gs + np.einsum("wpk,p->wk", B, du))[..., None])[..., 0]
    return du, deta
