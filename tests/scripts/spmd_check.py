"""Run by tests/test_reproducibility.py in fresh processes: the families' sweeps on several devices.

Usage:
  python tests/scripts/spmd_check.py OUT FAMILIES devices N          N forced host devices in this process
  python tests/scripts/spmd_check.py OUT FAMILIES process I N PORT   process I of N, on loopback (jax.distributed)

FAMILIES: comma-separated names from tests/families.py.  Writes OUT/<family>.npz (the sweep's metrics) from
process 0, and OUT/info.json.
"""

import json
import os
import sys
from pathlib import Path

out, families, mode, args = Path(sys.argv[1]), sys.argv[2].split(","), sys.argv[3], sys.argv[4:]
import jax  # noqa: E402
import numpy as np  # noqa: E402

from ecjax import host  # noqa: E402

if mode == "devices":
    host.use_all_cores(int(args[0]))  # as the ecjax command and experiments/ do, with a chosen count

jax.config.update("jax_enable_x64", True)  # as tests/conftest.py: the parent compares in the same precision
if mode == "process":
    pid, n, port = map(int, args)
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=n, process_id=pid)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from families import FAMILIES, flat, run  # noqa: E402

unknown = sorted(set(families) - set(FAMILIES))
if unknown:
    sys.exit(f"spmd_check.py: unknown families {unknown}; known: {FAMILIES}")

from ecjax.sweeps import sweep  # noqa: E402

writer = jax.process_index() == 0
out.mkdir(parents=True, exist_ok=True)
for fam in families:
    # the tabular sweep also goes through a resume folder: in several processes only process 0 writes there
    res = run(fam, devices="all", resume=out / "resume" if fam == "tabular" else None)
    if writer:
        np.savez(out / f"{fam}.npz", **flat(res))
default = sweep(lambda c, k: jax.random.uniform(k), None, None, seeds=4)  # devices left at its default
if writer:
    info = {"processes": jax.process_count(), "devices": len(jax.devices()), "local": len(jax.local_devices()),
            "resume_chunks": len(list((out / "resume" / "chunks").glob("*.npz"))),
            "default_sweep_devices": default.timing["devices"]}
    (out / "info.json").write_text(json.dumps(info))
