"""The ``ecjax`` command: sweep from a TOML file and flags, show, plot, rerun a row, and refuse bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ecjax import cli
from ecjax.sweeps import load, load_table
from ecjax.sweeps.store import write_manifest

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
    table, meta = load_table(swept / "s")
    assert len(table) == 2 * 3 * 3  # alpha × criterion × seeds
    assert meta["cli"]["grid"]["alpha"] == [0.0, 0.3] and meta["cli"]["grid"]["criterion"] == [0, 1, 2]
    assert sorted(set(table["alpha"])) == ["0.0", "0.3"]  # a scalar α broadcast to the α(s) map, labelled exactly
    assert sorted(set(table["alpha.value"])) == [0.0, 0.3]


def test_a_switch_takes_json_and_python_bools_and_refuses_anything_else(capsys):
    from ecjax.deep import ddpg

    base = ["sweep", "ddpg", "--set", "env=quadratic_bandit"]
    for text, want in (("false", False), ("False", False), ("true", True), ("True", True)):
        spec = {"experiment": "ddpg", "settings": {"env": "quadratic_bandit", "layer_norm": cli._value(text)},
                "grid": {}}
        _, cfg, _ = cli.build(spec)  # what `--set layer_norm=TEXT` builds
        assert isinstance(cfg, ddpg.DDPGConfig) and cfg.layer_norm is want, text
    for text in ("no", "0", "2"):  # "no" was truthy: the norm was on
        assert cli.main(base + ["--set", f"layer_norm={text}", "--set", "num_steps=200"]) == 2
        err = capsys.readouterr().err
        assert "argument 'layer_norm' must be True or False" in err and err.count("\n") == 1, err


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
    assert cli.main(["rerun", str(bad), "--row", "5"]) == 2  # an edited folder, no manifest: refused
    assert "manifest" in capsys.readouterr().err
    write_manifest(bad)  # vouched for: now the rerun itself must notice the tampered value
    assert cli.main(["rerun", str(bad), "--row", "5"]) == 1
    out = capsys.readouterr().out
    assert "does NOT match" in out and "episodes" in out and "package versions differ" in out


def test_rerun_takes_a_row_of_an_axis_of_names(tmp_path, capsys):
    """A grid axis of strings (``criterion=standard,expected``, the README's own example): the rerun picks the row's
    name and reproduces it (it once indexed the name itself and raised a TypeError)."""
    cfg = tmp_path / "study.toml"
    cfg.write_text(TOML)
    assert cli.main(["sweep", "--config", str(cfg), "--grid", "criterion=standard,expected", "--name", "n",
                     "--out", str(tmp_path), "--quiet"]) == 0
    table, _ = load_table(tmp_path / "n")
    assert sorted(set(table["criterion"])) == ["expected", "standard"]
    for row in (0, len(table) - 1):
        assert cli.main(["rerun", str(tmp_path / "n"), "--row", str(row)]) == 0
    assert "identical" in capsys.readouterr().out


def test_show_reads_curves_at_a_point_and_refuses_tables(swept, capsys):
    assert cli.main(["show", str(swept / "s"), "--metrics", "v_greedy", "episodes", "--at", "1000"]) == 0
    out = capsys.readouterr().out
    assert "v_greedy (curve)" in out and "curves at step 1000" in out and "expected" in out
    for argv, match in ((["--metrics", "q"], "tables"), (["--at", "last:0"], "last:K"), (["--at", "7"], "step 7"),
                        (["--metrics", "nope"], "not metrics"), (["--metrics", "v_mix", "v_mix"], "named twice")):
        assert cli.main(["show", str(swept / "s"), *argv]) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1, err


def test_show_and_plot(swept, capsys):
    assert cli.main(["show", str(swept / "s")]) == 0
    out = capsys.readouterr().out
    assert "±" in out and out.count("\n") >= 2 * 3 + 1
    assert cli.main(["plot", str(swept / "s"), "--metrics", "v_mix"]) == 0
    assert (swept / "s" / "plot.png").stat().st_size > 1000


def test_reading_commands_refuse_a_bad_level_and_another_file_type_in_one_line(swept, tmp_path, capsys):
    # show printed means without intervals at level 1 or nan, and plot wrote PNG bytes under any name
    s = str(swept / "s")
    for argv, match in [(["show", s, "--level", "1"], "argument --level"), (["show", s, "--level", "nan"], "--level"),
                        (["show", s, "--level", "0"], "--level"), (["plot", s, "--out", str(tmp_path / "p.pdf")],
                        "write a .png"), (["report", s, "--out", str(tmp_path / "r.png")], "write a .html")]:
        assert cli.main(argv) == 2, argv
        captured = capsys.readouterr()
        assert match in captured.err and captured.err.count("\n") == 1 and not captured.out, (argv, captured)
    assert not list(tmp_path.iterdir())


READS = """
import json, sys
from ecjax import cli
codes = [cli.main(argv) for argv in json.loads(sys.argv[1])]
print(json.dumps({"codes": codes, "imported": [m for m in ("jax", "flax", "scipy.stats") if m in sys.modules]}))
"""


def test_reading_results_starts_neither_jax_nor_scipy_stats(swept, tmp_path):
    # Both took 2-4 s of each `ecjax show` or `plot` (and show asked scipy for one t quantile per cell); reading a
    # sweep needs neither. A fresh process: this one has imported JAX long ago.
    s = str(swept / "s")
    reads = [["show", s], ["show", s, "--metrics", "v_mix", "--at", "last:2", "--level", "0.8"],
             ["plot", s, "--out", str(tmp_path / "p.png")], ["report", s, "--out", str(tmp_path / "r.html")]]
    done = subprocess.run([sys.executable, "-c", READS, json.dumps(reads)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got == {"codes": [0, 0, 0, 0], "imported": []}
    assert (tmp_path / "p.png").stat().st_size > 1000 and (tmp_path / "r.html").stat().st_size > 1000


@pytest.mark.parametrize("argv, match", [
    (["sweep", "nope"], "EXPERIMENT"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0:1"], "alpha"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0:1:x"], "start:stop:count"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0,2"], "alpha"),
    (["sweep", "cliff-qlearning", "--grid", "gamma_typo=1,2"], "gamma_typo"),
    # the first of two values dropped, or one grid point run twice and counted as twice the seeds (ran before)
    (["sweep", "cliff-qlearning", "--grid", "alpha=0.1", "--grid", "alpha=0.2"], "'alpha' is given twice"),
    (["sweep", "cliff-qlearning", "--set", "lr=0.1", "--set", "lr=0.2"], "'lr' is given twice"),
    (["sweep", "cliff-qlearning", "--grid", "alpha=0.1,0.3,0.1"], "one point twice, at positions 0 and 2"),
    (["sweep", "cliff-qlearning", "--set", "lr"], "--set"),
    (["sweep", "cliff-qlearning", "--seeds", "0"], "--seeds"),
    (["sweep", "cliff-qlearning", "--budget", "lots"], "memory_budget"),
    (["sweep", "cliff-qlearning", "--config", "/no/such.toml"], "--config"),
    (["sweep", "ddpg"], "env"),
    (["show", "/no/such/dir"], "RESULTS_DIR"),
    # argparse kept the last of two and dropped the first silently
    (["sweep", "cliff-qlearning", "--seeds", "2", "--seeds=3"], "argument --seeds is given 2 times; give it once"),
    (["compare", "/no/such", "--baseline", "criterion=0", "--baseline", "criterion=1"], "--baseline is given 2 times"),
    # every grid value passes the builder's checks (it ran and returned q = inf before)
    (["sweep", "cliff-qlearning", "--grid", "mdp.gamma=0.5,1.5"], "mdp.gamma"),
    # floats on an integer leaf are refused, not truncated (they ran as 1 and 0 before)
    (["sweep", "cliff-qlearning", "--grid", "criterion=1.5,0.99"], "criterion"),
    (["sweep", "cliff-qlearning", "--grid", "criterion=expected,greedy"], "criterion"),
    (["sweep", "cliff-qlearning", "--grid", "num_steps=1000.5"], "num_steps"),
    # unknown keys list the valid ones (a dataclass TypeError before)
    (["sweep", "cliff-qlearning", "--set", "bogus=1"], "valid keys: alpha"),
    (["sweep", "cliff-qlearning", "--set", "layout=nope"], "'layout' must be one of"),
    (["sweep", "cliff-qlearning", "--set", "lr=[1,2]"], "lr"),
    # a string on the α(s) map was reported as a shape error; nan is a number the check refuses (it was a string)
    (["sweep", "cliff-qlearning", "--grid", "alpha=abc,0.1"], "grid axis 'alpha' holds strings"),
    (["sweep", "cliff-qlearning", "--grid", "lr=nan,0.1"], "argument 'lr' must lie in (0.0, inf); got [nan]"),
    (["sweep", "cliff-qlearning", "--budget", "inf"], "memory_budget"),
    (["sweep", "cliff-qlearning", "--budget", "1e400GB"], "memory_budget"),
    (["sweep", "cliff-qlearning", "--budget", "nan"], "memory_budget"),
    # no allocation until the kernel kills us: the host tables are counted first
    (["sweep", "cliff-qlearning", "--seeds", "1000000000", "--budget", "1GB"], "memory_budget"),
    (["sweep", "cliff-qlearning", "--name", "x" * 300], "name"),
    (["sweep", "cliff-qlearning", "--devices", "two"], "--devices"),
    (["sweep", "cliff-qlearning", "--host-devices", "0"], "--host-devices"),
    # in-process, JAX already runs on its devices: an explicit other count cannot be had
    (["sweep", "cliff-qlearning", "--host-devices", "7"], "before any JAX operation"),
    (["sweep", "cliff-qlearning", "--batch-size", "1"], "batch_size"),
])
def test_bad_input_is_refused_with_a_clear_error_and_nothing_written(argv, match, tmp_path, capsys):
    rc = cli.main(argv + (["--out", str(tmp_path), "--quiet"] if argv[0] == "sweep" else []))
    assert rc == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1, err  # one line, no traceback
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("text, match", [
    (b"config = [1, 2, 3]", "'config' must be a table"),
    (b"grid = 3", "'grid' must be a table"),
    (b"seeds = 'many'", "'seeds' must be a positive integer"),
    (b"experiment = 'cliff-qlearning'\n[config]\nlr = '\xff\xfe'", "UTF-8"),
    (b"experiment = 'cliff-qlearning'\nsplit_axes = [1]", "split_axes"),
])
def test_a_bad_config_file_is_named_in_one_line(text, match, tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_bytes(text)
    assert cli.main(["sweep", "cliff-qlearning", "--config", str(f), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert match in err and str(f) in err and err.count("\n") == 1, err
    assert not (tmp_path / "out").exists()


def test_an_unwritable_output_is_refused_before_the_sweep_runs(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    assert cli.main(["sweep", "cliff-qlearning", "--out", str(blocker / "sub"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "(--out)" in err and "cannot be written" in err and err.count("\n") == 1, err


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    argv = ["sweep", "cliff-qlearning", "--set", "num_steps=1000", "--set", "eval_every=500", "--set",
            "max_episodes=2", "--grid", "criterion=expected,surrogate", "--grid", "alpha=0.1234561,0.1234564",
            "--seeds", "2", "--out", str(out), "--quiet"]
    return out, argv


def test_names_exact_labels_and_no_silent_overwrite(tiny, capsys):
    out, argv = tiny
    assert cli.main(argv + ["--name", "run"]) == 0
    table, meta = load_table(out / "run")
    assert list(table["criterion"].unique()) == ["expected", "surrogate"]  # names on the command line
    assert list(table["criterion.value"].unique()) == [1, 2]
    assert sorted(table["alpha"].unique()) == ["0.1234561", "0.1234564"]  # %g made these one group
    assert cli.main(["show", str(out / "run")]) == 0
    assert capsys.readouterr().out.count("0.123456") >= 4  # 2 criteria x 2 alphas, apart
    # the same name again is refused before any work, unless --overwrite (which replaces the folder whole)
    (out / "run" / "plot.png").write_bytes(b"old figure")
    assert cli.main(argv + ["--name", "run"]) == 2
    assert "overwrite" in capsys.readouterr().err
    assert cli.main(argv + ["--name", "run", "--overwrite"]) == 0
    assert not (out / "run" / "plot.png").exists()
    # the default name does not collide: experiment and time
    assert cli.main(argv) == 0
    made = [p.name for p in out.iterdir() if p.name.startswith("cliff-qlearning-")]
    assert len(made) == 1


def test_a_write_error_is_one_line(tiny, monkeypatch, capsys):
    out, argv = tiny
    import ecjax.sweeps

    def full(*a, **k):
        raise OSError(28, "No space left on device", str(out / "full"))

    monkeypatch.setattr(ecjax.sweeps, "save", full)
    assert cli.main(argv + ["--name", "full"]) == 2
    err = capsys.readouterr().err
    assert "No space left on device" in err and err.count("\n") == 1


def test_show_refuses_a_folder_that_is_not_a_sweep(swept, tmp_path, capsys):
    import pandas as pd

    for name in ("nogrid", "norows"):
        d = tmp_path / name
        d.mkdir()
        meta = json.loads((swept / "s" / "metadata.json").read_text())
        table = pd.read_parquet(swept / "s" / "table.parquet")
        if name == "nogrid":
            del meta["grid"]
        else:
            table = table.iloc[:0]
        table.to_parquet(d / "table.parquet", index=False)
        (d / "metadata.json").write_text(json.dumps(meta))
        write_manifest(d)
        for cmd in ("show", "plot", "rerun"):
            assert cli.main([cmd, str(d)] + (["--row", "0"] if cmd == "rerun" else [])) == 2
            err = capsys.readouterr().err
            assert "RESULTS_DIR" in err and err.count("\n") == 1, err


def test_resume_and_restart_from_the_command_line(tiny, capsys):
    out, argv = tiny
    run = argv + ["--name", "res", "--resume", "--chunk-size", "2"]
    assert cli.main(run) == 0 and "4 of 4 chunks run" in capsys.readouterr().out
    assert cli.main(run) == 0 and "0 of 4 chunks run" in capsys.readouterr().out  # picked up, not rerun
    changed = [a if a != "num_steps=1000" else "num_steps=2000" for a in run]
    assert cli.main(changed) == 2
    err = capsys.readouterr().err
    assert "different sweep" in err and "--restart" in err and err.count("\n") == 1
    assert cli.main(changed + ["--restart"]) == 0 and "4 of 4 chunks run" in capsys.readouterr().out
    assert load(out / "res").metadata["cli"]["settings"]["num_steps"] == 2000


def test_eval_plays_a_stored_tabular_agent_at_the_learner_own_exact_values(swept, capsys):
    from ecjax import play

    rows = load(swept / "s", agents=False)
    row = int(np.flatnonzero((rows.axes["criterion"] == 2) & (rows.axis_index["alpha"] == 1))[0])  # Surrogate, α 0.3
    cfg, agent, _ = cli._saved_agent(str(swept / "s"), row)  # q and q_alpha from the table (nothing kept)
    for beta, curve in ((0.0, "v_greedy"), (0.3, "v_mix")):  # the learner's exact evaluation at its last point
        out = play.evaluate(cfg, agent, beta, episodes=2)
        np.testing.assert_allclose(out["exact"], rows.metrics[curve][row][-1], rtol=1e-9)
    assert cli.main(["eval", str(swept / "s"), "--row", str(row), "--beta", "0", "0.3", "--episodes", "20"]) == 0
    out = capsys.readouterr().out
    assert "β = 0:" in out and "β = 0.3:" in out and "(exact " in out and "scale: discounted return" in out


def test_render_draws_a_stored_tabular_agent_episode(swept, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "e.gif"
    assert cli.main(["render", str(swept / "s"), "--row", "4", "--steps", "12", "--fps", "10", "--out", str(out)]) == 0
    steps = int(capsys.readouterr().out.split(": ")[1].split(" steps")[0])
    # The episode replayed here from the stored agent, with the command's defaults: its own length.
    from ecjax import play

    cfg, agent, _ = cli._saved_agent(str(swept / "s"), 4)
    ro = play.rollout(cfg, agent, play.default_explore(cfg), seed=0, steps=12)
    assert steps == len(ro["reward"])
    gif = Image.open(out)
    shown = 0  # Pillow merges repeated frames into one longer frame: count them by their time on screen
    for i in range(gif.n_frames):
        gif.seek(i)
        shown += gif.info["duration"]
    assert steps == 12 and shown == (steps + 1) * 100  # --steps 12 recorded; 10 frames per second: the first state, then each step
    assert cli.main(["render", str(swept / "s"), "--row", "4", "--steps", "5", "--out", str(tmp_path / "e.png")]) == 0
    assert Image.open(tmp_path / "e.png").size[1] == 80  # a strip of the 4 x 12 grid's frames


@pytest.mark.parametrize("argv, match", [
    (["eval", "{d}", "--row", "99"], "argument --row must lie in [0, 17]"),
    (["eval", "{d}", "--row", "0", "--beta", "2"], "argument --beta (β) must be a number in [0, 1]"),
    (["eval", "{d}", "--row", "0", "--episodes", "0"], "argument --episodes must be a positive integer"),
    (["eval", "{d}", "--row", "0", "--seed", "-1"], "argument --seed must be an integer in [0, 2**32)"),
    (["eval", "{d}", "--row", "0", "--beta", "0.1", "0", "0.1"], "argument --beta gives [0.1] twice"),
    (["eval", "{d}", "--row", "0", "--beta", "inf"], "argument --beta (β) must be a number in [0, 1]"),
    (["render", "{d}", "--row", "0", "--out", "{t}/x.html"], "must end in one of ['.gif', '.png']"),
    (["render", "{d}", "--row", "0", "--out", "{t}/no/x.gif"], "does not exist"),
    (["render", "{d}", "--row", "0", "--fps", "0"], "argument --fps must be a number of frames per second in (0, 50]"),
    (["render", "{d}", "--row", "0", "--fps", "inf"], "argument --fps must be a number of frames per second"),
    (["render", "{d}", "--row", "0", "--fps", "1000"], "in (0, 50]"),  # viewers would show 10 frames a second
    (["eval", "{t}", "--row", "0"], "is not a results folder"),
])
def test_eval_and_render_refuse_bad_input_in_one_line(swept, tmp_path, capsys, argv, match):
    argv = [a.format(d=swept / "s", t=tmp_path) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1, err
    assert not list(tmp_path.iterdir())  # nothing written


@pytest.mark.slow
def test_a_ddqn_sweep_keeps_its_agents_and_rerun_eval_and_render_use_them(tmp_path, capsys):
    from PIL import Image

    argv = ["sweep", "ddqn", "--set", "env=T-Cliff-Walking", "--set", "num_steps=400", "--set", "eval_every=200",
            "--set", "learning_starts=100", "--set", "buffer_size=400", "--set", "eval_envs=1", "--set",
            "eval_steps=20", "--grid", "criterion=0,1", "--seeds", "2", "--keep", "params", "--name", "d", "--out",
            str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    res = load(tmp_path / "d")
    assert res.agents["params"]["params"]["Dense_0"]["kernel"].shape[0] == 4 and not any("params" in m for m in res.metrics)
    assert cli.main(["rerun", str(tmp_path / "d"), "--row", "3"]) == 0  # the kept agent is compared too
    assert cli.main(["eval", str(tmp_path / "d"), "--row", "3", "--episodes", "4", "--beta", "0.001", "1"]) == 0
    out = capsys.readouterr().out
    assert "identical" in out and "ε = 0.001:" in out and "ε = 1:" in out and "T-Cliff-Walking" in out
    assert cli.main(["render", str(tmp_path / "d"), "--row", "3", "--steps", "10", "--out", str(tmp_path / "r.png")]) == 0
    assert "10 steps at ε = 0.001" in capsys.readouterr().out  # a barely trained agent: no episode ends in 10
    assert Image.open(tmp_path / "r.png").size == (11 * (240 + 4) - 4, 80)  # the start and 10 steps, side by side


@pytest.mark.slow
def test_a_brax_ddpg_agent_renders_as_brax_html(tmp_path, capsys):
    argv = ["sweep", "ddpg", "--set", "env=inverted_pendulum", "--set", "num_steps=200", "--set", "eval_every=100",
            "--set", "learning_starts=64", "--set", "buffer_size=200", "--set", "eval_envs=1", "--set", "eval_steps=20",
            "--set", "max_episode_steps=20", "--seeds", "2", "--keep", "actor,obs_stats", "--name", "p", "--out",
            str(tmp_path), "--quiet"]
    assert cli.main(argv) == 0
    assert cli.main(["eval", str(tmp_path / "p"), "--row", "1", "--episodes", "3"]) == 0
    assert "σ' = 0:" in capsys.readouterr().out
    assert cli.main(["render", str(tmp_path / "p"), "--row", "1", "--beta", "0.1"]) == 0
    html = (tmp_path / "p" / "render_row1.html").read_text()
    assert "Brax visualizer" in html and "var system" in html
    assert cli.main(["render", str(tmp_path / "p"), "--row", "1", "--out", str(tmp_path / "x.gif")]) == 2
    assert "must end in one of ['.html']" in capsys.readouterr().err
