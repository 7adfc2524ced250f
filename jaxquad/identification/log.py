"""A flight log: the commands a vehicle received and what was measured, sampled at one rate (docs/identification.md).

The CSV has one header row of column names, each optionally followed by its unit in brackets (`gyro_x [rad/s]`);
a stated unit must be the one below. Columns come in groups, each whole or absent:

    t                                   [s]       time stamps, strictly increasing, one sample time apart
    motor_1 .. motor_4                  [rad/s]   rotor speed commands, in the mixer's rotor order   } one of the
    f, tau_x, tau_y, tau_z              [N, N m]  commanded thrust and body torques                  } two commands
    x, y, z                             [m]       position, NED (motion capture)
    roll, pitch, yaw                    [rad]     attitude, z-y-x Euler angles (motion capture)
    gyro_x, gyro_y, gyro_z              [rad/s]   gyroscope
    accel_x, accel_y, accel_z           [m/s^2]   accelerometer (specific force, body axes)
    flow_x, flow_y, flow_z              [m/s]     optical-flow velocity (body axes)
    altitude                            [m]       sonar (height above the ground)
    pressure                            [Pa]      barometer
    est_x, est_y, est_z                 [m]       the on-board estimator's position
    est_roll, est_pitch, est_yaw        [rad]     the on-board estimator's attitude

Row k's commands act from t_k to t_{k+1} (zero-order hold); its readings are taken at t_k, the accelerometer's under
the command of row k - 1 (the one acting up to t_k). Rows with a NaN are skipped and counted, and a skipped row
splits the log there.

A MAT-file (MATLAB's `save`, format 7 or earlier) holds the same columns as variables of those names, each a vector
of one length, in the units above (`save('flight.mat', 't', 'motor_1', ..., '-v7')`); other variables are ignored.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxquad.core.errors import JaxquadError

GROUPS: dict[str, tuple[tuple[str, ...], str]] = {
    "t": (("t",), "s"),
    "motors": (("motor_1", "motor_2", "motor_3", "motor_4"), "rad/s"),
    "wrench": (("f", "tau_x", "tau_y", "tau_z"), "N, N m"),
    "position": (("x", "y", "z"), "m"),
    "attitude": (("roll", "pitch", "yaw"), "rad"),
    "gyro": (("gyro_x", "gyro_y", "gyro_z"), "rad/s"),
    "accel": (("accel_x", "accel_y", "accel_z"), "m/s^2"),
    "flow": (("flow_x", "flow_y", "flow_z"), "m/s"),
    "altitude": (("altitude",), "m"),
    "pressure": (("pressure",), "Pa"),
    "est_position": (("est_x", "est_y", "est_z"), "m"),
    "est_attitude": (("est_roll", "est_pitch", "est_yaw"), "rad"),
}
"""Every column group: its columns, in order, and their unit."""
COMMANDS = ("motors", "wrench")
"""The command groups; a log has at least one (motors is used where both are)."""
UNITS = {
    c: ("N" if c == "f" else "N m" if c.startswith("tau") else unit) for cols, unit in GROUPS.values() for c in cols
}
"""The unit of every column."""
TIME_JITTER = 0.01
"""How far one time step may be from the log's median step (a fraction of it) [-]."""
GYRO_RANGE = 35.0
"""A rate beyond it [rad/s] is read as degrees per second (the Mambo's gyro spans +-2000 deg/s = 34.9 rad/s)."""


@dataclasses.dataclass(frozen=True)
class FlightLog:
    """A checked log: uniform time stamps and whole column groups, NaN rows removed."""

    t: np.ndarray
    """(N,) time stamps [s]."""
    columns: dict[str, np.ndarray]
    """Column name -> (N,) values, SI units (GROUPS)."""
    segments: tuple[tuple[int, int], ...]
    """[start, stop) row ranges without a skipped row inside (one for a log without NaN rows)."""
    skipped: int = 0
    """Rows dropped for a NaN."""
    name: str = "log"
    """The file's stem, for reports."""

    @property
    def dt(self) -> float:
        """The sample time [s]."""
        return float(np.median(np.diff(self.t)))

    @property
    def groups(self) -> tuple[str, ...]:
        """The column groups present, in GROUPS' order."""
        return tuple(g for g, (cols, _) in GROUPS.items() if cols[0] in self.columns)

    def group(self, name: str) -> np.ndarray:
        """(N, width) the values of a group's columns."""
        return np.stack([self.columns[c] for c in GROUPS[name][0]], axis=1)


def _header(cell: str, path: str) -> tuple[str, str | None]:
    """(column name, stated unit or None) of a header cell `name [unit]`."""
    cell = cell.strip()
    if "[" not in cell:
        return cell, None
    name, _, rest = cell.partition("[")
    if not rest.endswith("]"):
        raise JaxquadError(f"{path}: header cell {cell!r} opens a unit with '[' and does not close it with ']'")
    return name.strip(), rest[:-1].strip()


def read_mat(path: Path) -> FlightLog:
    """The log in a MAT-file (module docstring), checked.

    Raises:
        JaxquadError: not a MAT-file, one of format 7.3 (HDF5), none of the columns among its variables, a column
            that is not a numeric vector or of another length than t, and every check of check_log.
    """
    import scipy.io

    try:
        doc = scipy.io.loadmat(str(path), squeeze_me=True)
    except NotImplementedError:
        raise JaxquadError(f"log {path}: a MAT-file of format 7.3 (HDF5); save it with -v7") from None
    except (scipy.io.matlab.MatReadError, ValueError, TypeError, OSError) as e:
        raise JaxquadError(f"log {path}: not a MAT-file that scipy.io.loadmat reads ({e})") from None
    found = sorted(k for k in doc if not k.startswith("__"))
    names = [n for n in UNITS if n in doc]
    if not names:
        raise JaxquadError(
            f"log {path}: none of its variables {found} is a log column; save the columns of docs/identification.md "
            f"under their names ({', '.join(UNITS)}), each a vector in its unit"
        )
    columns = {}
    for n in names:
        v = np.asarray(doc[n])
        if v.ndim != 1 or not np.issubdtype(v.dtype, np.number):
            raise JaxquadError(f"log {path}: variable {n} is {v.dtype} of shape {v.shape}; it must be a numeric vector")
        columns[n] = v.astype(np.float64)
    lengths = {n: len(v) for n, v in columns.items()}
    if len(set(lengths.values())) > 1:
        raise JaxquadError(f"log {path}: the columns differ in length {lengths}; every one needs a value per sample")
    return check_log(columns, path.stem, str(path))


def read_log(path: str | Path) -> FlightLog:
    """The log at `path` (CSV, or a MAT-file by its .mat suffix: read_mat), checked.

    Raises:
        JaxquadError: a missing file, a header without t or without a whole command group, an unknown or repeated
            column, a stated unit other than the documented one, a value that is not a number, read_mat's refusals,
            and every check of check_log (time stamps, magnitudes, length).
    """
    path = Path(path)
    if not path.is_file():
        raise JaxquadError(f"log {path}: no such file")
    if path.suffix.lower() == ".mat":
        return read_mat(path)
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise JaxquadError(f"log {path}: the file is empty; it needs a header row and samples")
    names = []
    for cell in rows[0]:
        name, unit = _header(cell, str(path))
        if name not in UNITS:
            raise JaxquadError(
                f"log {path}: unknown column {name!r}; the columns are those of docs/identification.md: "
                f"{', '.join(UNITS)}"
            )
        if unit is not None and unit.replace(" ", "") != UNITS[name].replace(" ", ""):
            raise JaxquadError(
                f"log {path}: column {name} is in [{unit}]; jaxquad reads it in [{UNITS[name]}]: convert it "
                "(or drop the unit from the header if it is in fact that)"
            )
        if name in names:
            raise JaxquadError(f"log {path}: column {name!r} appears twice")
        names.append(name)
    body = rows[1:]
    values = np.full((len(body), len(names)), np.nan)
    for i, row in enumerate(body):
        if len(row) != len(names):
            raise JaxquadError(f"log {path}: row {i + 2} has {len(row)} cells, the header {len(names)}")
        for j, cell in enumerate(row):
            try:
                values[i, j] = float(cell) if cell.strip() else math.nan
            except ValueError:
                raise JaxquadError(f"log {path}: row {i + 2}, column {names[j]}: {cell!r} is not a number") from None
    return check_log({n: values[:, j] for j, n in enumerate(names)}, path.stem, str(path))


def check_log(columns: dict[str, np.ndarray], name: str = "log", where: str | None = None) -> FlightLog:
    """A FlightLog from columns (name -> (N,) array, SI units), with every check of the format.

    Raises:
        JaxquadError: no t column, a partial group, no command group or no measured group, time stamps that repeat,
            go back or are not one sample time apart, values whose size says another unit (degrees for radians,
            degrees per second, g for m/s^2, milliseconds), or no stretch without NaN rows.
    """
    where = where or name
    unknown = sorted(set(columns) - set(UNITS))
    if unknown:
        raise JaxquadError(f"log {where}: unknown column {unknown[0]!r}; the columns are: {', '.join(UNITS)}")
    if "t" not in columns:
        raise JaxquadError(f"log {where}: no t column (time stamps [s])")
    for group, (cols, _) in GROUPS.items():
        present = [c for c in cols if c in columns]
        if present and len(present) < len(cols):
            missing = [c for c in cols if c not in columns]
            raise JaxquadError(f"log {where}: the {group} columns come together; {', '.join(missing)} missing")
    if not any(GROUPS[g][0][0] in columns for g in COMMANDS):
        raise JaxquadError(
            f"log {where}: no commands: give motor_1 .. motor_4 [rad/s] or f [N], tau_x, tau_y, tau_z [N m]"
        )
    measured = [g for g in GROUPS if g not in ("t", *COMMANDS) and GROUPS[g][0][0] in columns]
    if not measured:
        raise JaxquadError(f"log {where}: nothing measured; give at least one of the measured column groups")
    values = {k: np.asarray(v, dtype=np.float64).reshape(-1) for k, v in columns.items()}
    n = len(values["t"])
    if any(len(v) != n for v in values.values()):
        raise JaxquadError(f"log {where}: the columns have different lengths")
    bad = ~np.all(np.isfinite(np.stack(list(values.values()), axis=1)), axis=1)
    keep = np.flatnonzero(~bad)
    if keep.size < 2:
        raise JaxquadError(f"log {where}: fewer than two rows without a NaN")
    t = values["t"][keep]
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.flatnonzero(dt <= 0)[0])
        what = "repeats" if dt[i] == 0 else "goes back"
        raise JaxquadError(
            f"log {where}: time {what} at t = {t[i + 1]:.6g} s (after {t[i]:.6g} s, row {keep[i + 1] + 2} of the "
            "file); time stamps must increase strictly"
        )
    gaps = np.flatnonzero(np.diff(keep) > 1)  # a skipped row between keep[i] and keep[i + 1]
    step = float(np.median(dt))
    steady = np.delete(dt, gaps)
    if steady.size and np.max(np.abs(steady - step)) > TIME_JITTER * step:
        i = int(np.argmax(np.abs(steady - step)))
        raise JaxquadError(
            f"log {where}: the sample time varies ({steady[i]:.6g} s against the median {step:.6g} s, more than "
            f"{TIME_JITTER:.0%}); the fit holds each command for one sample time: resample the log to a fixed rate"
        )
    if step >= 0.5:
        raise JaxquadError(f"log {where}: a sample time of {step:g} s; is t in milliseconds? jaxquad reads seconds")
    values = {k: v[keep] for k, v in values.items()}
    _check_magnitudes(values, where)
    bounds = np.concatenate([[0], gaps + 1, [keep.size]])
    segments = tuple((int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True))
    return FlightLog(
        t=t, columns={k: v for k, v in values.items() if k != "t"}, segments=segments, skipped=int(bad.sum()), name=name
    )


def _check_magnitudes(cols: dict[str, np.ndarray], where: str) -> None:
    """A JaxquadError for values whose size gives another unit away."""
    for c in ("roll", "pitch", "yaw", "est_roll", "est_pitch", "est_yaw"):
        top = np.pi if c.endswith(("roll", "pitch")) else 2.0 * np.pi
        if c in cols and np.max(np.abs(cols[c])) > top + 1e-6:
            raise JaxquadError(
                f"log {where}: |{c}| reaches {np.max(np.abs(cols[c])):.4g}, beyond {top:.4g}: the angles look like "
                "degrees; jaxquad reads radians (multiply by pi / 180)"
            )
    for c in GROUPS["gyro"][0]:
        if c in cols and np.max(np.abs(cols[c])) > GYRO_RANGE:
            raise JaxquadError(
                f"log {where}: |{c}| reaches {np.max(np.abs(cols[c])):.4g}, beyond the gyro's {GYRO_RANGE:g} rad/s: "
                "the rates look like deg/s; jaxquad reads rad/s (multiply by pi / 180)"
            )
    if "accel_x" in cols:
        g = np.median(np.linalg.norm(np.stack([cols[c] for c in GROUPS["accel"][0]], axis=1), axis=1))
        if g < 3.0:
            raise JaxquadError(
                f"log {where}: the accelerometer's median magnitude is {g:.3g}, where flight reads about 9.8 m/s^2: "
                "it looks like units of g; jaxquad reads m/s^2 (multiply by 9.81)"
            )


def write_log(path: str | Path, t: np.ndarray, columns: dict[str, np.ndarray]) -> Path:
    """Write a log in the format above (units in the header, 17 significant digits), creating its folder.

    Raises:
        JaxquadError: an unknown column.
    """
    unknown = sorted(set(columns) - set(UNITS))
    if unknown:
        raise JaxquadError(f"write_log: unknown column {unknown[0]!r}")
    names = [c for c in UNITS if c in columns and c != "t"]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    table = np.column_stack([np.asarray(t, dtype=np.float64)] + [np.asarray(columns[c], np.float64) for c in names])
    header = ",".join(f"{c} [{UNITS[c]}]" for c in ["t", *names])
    np.savetxt(path, table, delimiter=",", header=header, comments="", fmt="%.17g")
    return path
