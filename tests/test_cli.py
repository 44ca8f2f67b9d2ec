"""The ``ecjax`` command: sweep from a TOML file and flags, show, plot, rerun a row, and refuse bad input."""

import json

import numpy as np
import pytest

from ecjax import cli
from ecjax.sweeps import load

TOML = """
experiment = "cliff-qlearning"
seeds = 3
[config]
lr = 0.1
num_steps = 2000
eval_every = 1000
max_episodes = 2
[grid]
alpha = "0:0.3:2"
"""


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli")
    cfg = out / "study.toml"
    cfg.write_text(TOML)
    rc = cli.main(["sweep", "--config", str(cfg), "--grid", "criterion=0,1,2", "--name", "s", "--out", str(out),
                   "--quiet"])
    assert rc == 0
    return out


def test_sweep_from_toml_and_flags_writes_a_table_with_its_spec(swept):
    table, meta = load(swept / "s")
    assert len(table) == 2 * 3 * 3  # alpha × criterion × seeds
    assert meta["cli"]["grid"]["alpha"] == [0.0, 0.3] and meta["cli"]["grid"]["criterion"] == [0, 1, 2]
    assert sorted(set(table["alpha"])) == ["0", "0.3"]  # a scalar α broadcast to the α(s) map, labelled


def test_rerun_reproduces_rows_alone_and_reports_a_tampered_one(swept, capsys):
    for row in (0, 7, 17):
        assert cli.main(["rerun", str(swept / "s"), "--row", str(row)]) == 0
    assert "identical" in capsys.readouterr().out
    # tamper with one stored value: the rerun must notice
    import pandas as pd

    table = pd.read_parquet(swept / "s" / "table.parquet")
    bad = swept / "bad"
    bad.mkdir()
    table.loc[5, "episodes"] = table.loc[5, "episodes"] + 1
    table.to_parquet(bad / "table.parquet", index=False)
    meta = json.loads((swept / "s" / "metadata.json").read_text())
    meta["versions"] = {**meta["versions"], "jax": "0.0.0"}
    (bad / "metadata.json").write_text(json.dumps(meta))
    assert cli.main(["rerun", str(bad), "--row", "5"]) == 1
    out = capsys.readouterr().out
    assert "does NOT match" in out and "episodes" in out and "package versions differ" in out


def test_show_and_plot(swept, capsys):
    assert cli.main(["show", str(swept / "s")]) == 0
    out = capsys.readouterr().out
    assert "±" in out and out.count("\n") >= 2 * 3 + 1
    assert cli.main(["plot", str(swept / "s"), "--metrics", "v_mix"]) == 0
    assert (swept / "s" / "plot.png").stat().st_size > 1000


@pytest.mark.parametrize("argv, match", [
    (["sweep", "nope"], "EXPERIMENT"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0:1"], "alpha"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0:1:x"], "start:stop:count"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0,2"], "alpha"),
    (["sweep", "cliff-qlearning", "--grid", "gamma_typo=1,2"], "gamma_typo"),
    (["sweep", "cliff-qlearning", "--set", "lr"], "--set"),
    (["sweep", "cliff-qlearning", "--seeds", "0"], "--seeds"),
    (["sweep", "cliff-qlearning", "--budget", "lots"], "memory_budget"),
    (["sweep", "cliff-qlearning", "--config", "/no/such.toml"], "--config"),
    (["sweep", "ddpg"], "env"),
    (["show", "/no/such/dir"], "RESULTS_DIR"),
])
def test_bad_input_is_refused_with_a_clear_error_and_nothing_written(argv, match, tmp_path, capsys):
    rc = cli.main(argv + (["--out", str(tmp_path), "--quiet"] if argv[0] == "sweep" else []))
    assert rc == 2
    assert match in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
