"""Every CPU core as a JAX device, so that one sweep keeps the whole machine busy.

XLA:CPU runs a program on one device mostly on one thread when its ops are small (a tabular agent's
step is a few dozen scalar ops per agent): a one-device sweep of the tabular learners used 1.15 of
2 cores.  Exposing one host device per core and sharding the agents over them (``sweep``'s default
``devices="all"``) uses them all, with bitwise the same tabular results.

The number of host devices is fixed when JAX's CPU backend starts, at the first JAX operation, so
:func:`use_all_cores` must run before that: the ``ecjax`` command and the scripts in ``experiments/``
call it first thing; research code calls it right after ``import jax``::

    import jax
    import ecjax.host
    ecjax.host.use_all_cores()      # before any JAX operation
    # ... sweep(...) now shards its agents over one device per core

A choice already made is kept: ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` or
``jax.config.update("jax_num_cpu_devices", N)`` set by the user wins.
"""

from __future__ import annotations

import os
import platform
import warnings
from pathlib import Path

import jax

_FLAG = "--xla_force_host_platform_device_count"


class CoresWarning(UserWarning):
    """A sweep on the CPU runs on fewer host devices than the process has cores."""


def cpu_cores() -> int:
    """The CPU cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_model(cpuinfo: str | os.PathLike = "/proc/cpuinfo") -> str:
    """The CPU's model name (Linux's ``/proc/cpuinfo``; elsewhere ``platform.processor()``), or ``"unknown"``.

    XLA:CPU compiles for the host's instruction set, so two CPU models can round one program differently:
    results record the model beside the device.
    """
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _chosen_by_user() -> int | None:
    """The host device count the user asked for, if any (XLA_FLAGS or ``jax_num_cpu_devices``)."""
    for part in os.environ.get("XLA_FLAGS", "").split():
        if part.startswith(_FLAG + "="):
            return int(part.split("=", 1)[1])
    n = jax.config.jax_num_cpu_devices
    return None if n is None or n < 0 else int(n)


def use_all_cores(count: int | None = None) -> int:
    """Makes JAX's CPU backend expose ``count`` host devices (default: one per core); returns the count.

    Call it before any JAX operation.  Does nothing, and returns the user's count, where the user
    already chose one (``XLA_FLAGS`` or ``jax_num_cpu_devices``).

    Raises:
      ValueError: ``count`` is not a positive integer.
      RuntimeError: JAX's backend has already started with another count (call it earlier).
    """
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
        raise ValueError(f"argument 'count' must be None or a positive integer (host devices); got {count!r}")
    chosen = _chosen_by_user()
    if chosen is not None:
        return chosen
    want = cpu_cores() if count is None else count
    try:
        jax.config.update("jax_num_cpu_devices", want)
    except RuntimeError as e:  # the backend is already up: only fine if it already has what we want
        have = jax.local_device_count("cpu")
        if have != want:
            raise RuntimeError(f"JAX's CPU backend already started with {have} device(s); call "
                               f"ecjax.host.use_all_cores() before any JAX operation to get {want}") from e
    return want


def check_cores(devices_used: int) -> None:
    """Warns when a CPU sweep runs on fewer devices than there are cores (once per process, Python's
    default filter: one warning per call site and message)."""
    if jax.default_backend() != "cpu":
        return
    cores = cpu_cores()
    if devices_used < cores:
        warnings.warn(f"this sweep runs on {devices_used} CPU device(s) while the process has {cores} cores; small "
                      "per-agent ops then leave cores idle.  Call ecjax.host.use_all_cores() right after "
                      "'import jax', before any JAX operation (the ecjax command and experiments/ do), or set "
                      f"XLA_FLAGS={_FLAG}={cores}", CoresWarning, stacklevel=4)  # the caller of sweep
