"""The process-wide settings jaxquad runs under, in one place: float64, CPU cores as JAX devices, several processes.

`import jaxquad` calls configure() with its defaults, which the environment can change before Python starts:

- JAXQUAD_CPU_DEVICES=N: N CPU devices instead of one per core (1 opts out of the split);
- JAXQUAD_COORDINATOR=host:port, JAXQUAD_NUM_PROCESSES, JAXQUAD_PROCESS_ID: join the other processes first
  (jax.distributed), so that batches are split over the devices of all of them;
- XLA_FLAGS with --xla_force_host_platform_device_count: left as it is;
- XLA_FLAGS gets --xla_cpu_use_fusion_emitters=false unless it names that flag: XLA:CPU's loop fusions are then
  compiled by its classic emitters, which compile jaxquad's programs 20-40 % faster and run them as fast or faster
  (benchmarks/compile.py; docs/architecture.md);
- EQX_ON_ERROR (set to "nan" unless given): equinox's runtime checks inside compiled programs return NaN, which a
  rollout reports as divergence, instead of calling back to the host; only programs without host callbacks can be
  kept in JAX's persistent compilation cache.
"""

from __future__ import annotations

import os
import warnings

import jax

from jaxquad.core.errors import JaxquadError, cut
from jaxquad.core.parallel import join_processes, use_all_cpu_cores


def _env_int(name: str) -> int | None:
    value = os.environ.get(name)
    if value is None:
        return None
    try:
        return int(value)
    except ValueError:
        raise JaxquadError(f"{name}={cut(value)!r} must be a whole number (e.g. {name}=2), or unset it") from None


def configure(
    x64: bool = True,
    cpu_devices: int | None = None,
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
) -> None:
    """Set float64 and the devices batches are split over.

    x64: float64 throughout (what every comparison with the thesis and scipy needs). cpu_devices: CPU devices to
    expose (default: JAXQUAD_CPU_DEVICES, else one per core). coordinator, num_processes, process_id: join the other
    processes (default: the JAXQUAD_* variables; nothing to join without a coordinator).

    `import jaxquad` computes nothing, so `jaxquad.configure(cpu_devices=N)` right after it still takes effect. The
    device count can only be set before JAX's first computation: called later with a count JAX does not have, it
    warns (naming the fix) and goes on with the devices there are.
    """
    jax.config.update("jax_enable_x64", x64)
    _classic_cpu_fusion()
    coordinator = coordinator or os.environ.get("JAXQUAD_COORDINATOR")
    if coordinator and not jax.distributed.is_initialized():
        n_proc = num_processes if num_processes is not None else _env_int("JAXQUAD_NUM_PROCESSES")
        index = process_id if process_id is not None else _env_int("JAXQUAD_PROCESS_ID")
        if n_proc is None or index is None:
            raise JaxquadError(
                f"joining the processes at {coordinator} needs num_processes and process_id (or "
                "JAXQUAD_NUM_PROCESSES and JAXQUAD_PROCESS_ID)"
            )
        if n_proc < 1 or not 0 <= index < n_proc:
            raise JaxquadError(
                f"process_id {index} of {n_proc} processes (JAXQUAD_PROCESS_ID, JAXQUAD_NUM_PROCESSES): give at "
                f"least 1 process, and each an id from 0 to the count - 1"
            )
        join_processes(coordinator, n_proc, index)
    wanted = cpu_devices if cpu_devices is not None else _env_int("JAXQUAD_CPU_DEVICES")
    if wanted is not None and wanted < 1:
        name = "cpu_devices" if cpu_devices is not None else "JAXQUAD_CPU_DEVICES"
        raise JaxquadError(f"{name} = {wanted}: give at least 1 (or leave it unset for one CPU device per core)")
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if not use_all_cpu_cores(wanted):
        target = wanted or os.cpu_count() or 1
        have = jax.local_device_count("cpu") if _has_cpu() else 0
        if jax.default_backend() == "cpu" and have != target:
            warnings.warn(
                f"jaxquad: JAX was already running with {have} CPU device(s), so {target} cannot be set now; batches "
                f"run on {have}. Import jaxquad (or call jaxquad.configure(cpu_devices={target})) before any JAX "
                f"computation, or set JAXQUAD_CPU_DEVICES={have} to make this the intended count",
                RuntimeWarning,
                stacklevel=2,
            )


CLASSIC_FUSION = "--xla_cpu_use_fusion_emitters=false"


def _classic_cpu_fusion() -> None:
    """Add CLASSIC_FUSION to XLA_FLAGS before JAX's backends start (XLA reads its flags once, then), unless XLA_FLAGS
    already names the flag."""
    from jax._src import xla_bridge

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in flags and not xla_bridge.backends_are_initialized():
        os.environ["XLA_FLAGS"] = f"{flags} {CLASSIC_FUSION}".strip()


def _has_cpu() -> bool:
    try:
        jax.devices("cpu")
        return True
    except RuntimeError:
        return False
