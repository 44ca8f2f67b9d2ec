"""The test session's own setup (conftest.py)."""

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


def test_a_test_process_removes_its_compilation_cache_when_it_ends(tmp_path):
    # Every pytest process (each xdist worker too) makes a cache folder: left behind, they filled /tmp by 15 MB a run.
    code = ("import conftest, jax, pathlib; d = pathlib.Path(jax.config.jax_compilation_cache_dir); "
            "(d / 'entry').write_bytes(b'x'); print(d)")
    out = subprocess.run([sys.executable, "-c", code], cwd=TESTS, env={**os.environ, "TMPDIR": str(tmp_path)},
                         capture_output=True, text=True, check=True, timeout=300).stdout
    used = Path(out.strip().splitlines()[-1])
    assert used.parent == tmp_path and used.name.startswith("ecjax-test-xla-cache-")
    assert not used.exists()
