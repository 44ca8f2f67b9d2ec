"""The test session's own setup (conftest.py)."""

import os
import subprocess
import sys
from pathlib import Path

TESTS = Path(__file__).resolve().parent


CACHE_ENV = "ECJAX_TEST_XLA_CACHE"
# a process that imports conftest, writes an entry into its compilation cache, and prints the cache and the variable
CODE = ("import conftest, jax, os, pathlib; d = pathlib.Path(jax.config.jax_compilation_cache_dir); "
        f"(d / 'entry').write_bytes(b'x'); print(d, os.environ[{CACHE_ENV!r}])")


def _cache_of_a_test_process(env: dict) -> tuple[Path, str]:
    out = subprocess.run([sys.executable, "-c", CODE], cwd=TESTS, env=env, capture_output=True, text=True,
                         check=True, timeout=300).stdout
    used, passed_on = out.strip().splitlines()[-1].split()
    return Path(used), passed_on


def test_a_test_session_removes_its_compilation_cache_when_it_ends(tmp_path):
    # Left behind, the cache folders filled /tmp by 15 MB a run.
    env = {k: v for k, v in os.environ.items() if k != CACHE_ENV}
    used, passed_on = _cache_of_a_test_process({**env, "TMPDIR": str(tmp_path)})
    assert used.parent == tmp_path and used.name.startswith("ecjax-test-xla-cache-")
    assert passed_on == str(used)  # what the session's workers inherit
    assert not used.exists()


def test_a_worker_uses_its_sessions_cache_and_leaves_it_to_the_session(tmp_path):
    # xdist's workers share one cache (a program compiled in two files' workers compiles once); the session removes it
    shared = tmp_path / "session-cache"
    shared.mkdir()
    used, passed_on = _cache_of_a_test_process({**os.environ, CACHE_ENV: str(shared), "TMPDIR": str(tmp_path)})
    assert used == shared and passed_on == str(shared)
    assert (shared / "entry").read_bytes() == b"x" and sorted(p.name for p in tmp_path.iterdir()) == ["session-cache"]


def test_the_files_handed_out_first_exist():
    import conftest

    names = conftest.LONGEST_FIRST
    assert len(set(names)) == len(names) and all((TESTS / n).is_file() for n in names), names
