"""Every script in examples/ runs at its tiny size (``--tiny``), so none rots.

Each example runs as a researcher runs it, ``python examples/NAME.py --tiny``, in its own process;
two at a time, since each spends most of its few seconds compiling on one core. The assertions read
what it prints.
"""

import re
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
# Longest first, so that the two workers finish together.
NAMES = ("saved_agent", "custom_gymnax_env", "criteria_sweep", "vmap_hyperparameter", "custom_mdp")
NUMBER = r"[-+−]?\d+(?:\.\d+)?"


def _run(name: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(EXAMPLES / f"{name}.py"), "--tiny"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def runs():
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {name: pool.submit(_run, name) for name in NAMES}
    yield futures
    pool.shutdown(wait=True)


def output(runs, name: str) -> str:
    done = runs[name].result()
    assert done.returncode == 0, f"examples/{name}.py --tiny failed:\n{done.stdout}\n{done.stderr[-3000:]}"
    return done.stdout


def floats(text: str) -> list[float]:
    return [float(x.replace("−", "-")) for x in re.findall(NUMBER, text)]


def test_every_example_is_tested():
    assert {p.stem for p in EXAMPLES.glob("*.py")} == set(NAMES)


def test_custom_gymnax_env(runs):
    text = output(runs, "custom_gymnax_env")
    assert "scripted walk along the cliff: return 1\n" in text
    rows = [line.split() for line in text.splitlines() if line.split()[:1] in (["standard"], ["expected"],
                                                                                ["surrogate"])]
    assert [r[0] for r in rows] == ["standard", "expected", "surrogate"]
    test_returns = [float(r[4]) for r in rows]          # criterion n train train_ci test test_ci
    assert all(-1.0 <= x <= 1.0 for x in test_returns), rows


def test_custom_mdp(runs):
    text = output(runs, "custom_mdp")
    # Exact: the ledge without exploration, the detour at α = 0.3, and the bias within the theorem's bound.
    assert "v*(start) = 0.9000, π* takes short (the ledge)" in text
    assert "π*_α takes long (the detour)" in text
    bias, bound = map(float, re.search(r"= (\S+) ≤ αL/\(1−γ\) = (\S+)", text).groups())
    assert 0.0 < bias <= bound
    # Learned: Q-learning keeps the ledge, both exploration-conscious learners take the detour.
    assert "standard: takes the detour in 0% of runs" in text
    assert "expected: takes the detour in 100% of runs" in text
    assert "surrogate: takes the detour in 100% of runs" in text


def test_vmap_hyperparameter(runs):
    text = output(runs, "vmap_hyperparameter")
    table = [floats(line) for line in text.splitlines() if re.match(r"\s+\d", line)]
    assert len(table) == 4 and all(len(row) == 3 for row in table), text     # lr, v_mix at α = 0.1, α = 0.3
    # Each step size is another agent, and at α = 0.3 the exploring policy is worth less than at 0.1.
    assert len({row[1] for row in table}) > 1
    assert all(row[1] > row[2] for row in table)


def test_criteria_sweep(runs):
    text = output(runs, "criteria_sweep")
    assert text.startswith("60 agents, 50,000 steps each")
    iqm = re.search(r"IQM of v_mix.*?\n((?:.*\n){3})", text).group(1)
    assert [line.split(":")[0].strip() for line in iqm.splitlines()] == ["standard", "expected", "surrogate"]
    # On T-Cliff at α = 0.3 Q-learning falls off the cliff while exploring; Expected does not.
    p, lo, hi = map(float, re.search(r"expected: (\S+) \[(\S+), (\S+)\]", text.split("P(criterion >")[1]).groups())
    assert p > 0.9 and 0.0 <= lo <= p <= hi <= 1.0


def test_saved_agent(runs):
    text = output(runs, "saved_agent")
    assert "kept parts ['params']; loaded parameters equal to the sweep's: True" in text
    means = [floats(line)[1] for line in text.splitlines() if line.strip().startswith("ε = ")]
    assert len(means) == 3 and all(1.0 <= m <= 500.0 for m in means), means   # CartPole: 1 to 500 per episode
