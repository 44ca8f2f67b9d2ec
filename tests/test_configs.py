"""Configs that explain themselves (issue 17, parts 2 and 3): one declaration per field gives the builder's
signature, the check and the doc; replace and sweeps broadcast a scalar on a map the same way; the CLI lists
the experiments and refuses unknown keys in one line; building a config is fast; the tiny presets run."""

import dataclasses
import inspect
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ecjax import cli, presets
from ecjax.deep import ddpg, ddqn
from ecjax.sweeps import fields, grid, sweep
from ecjax.sweeps.store import describe

from helpers import toy_run

ROOT = Path(__file__).resolve().parents[1]
BANDIT = dict(num_steps=1_000, eval_every=500, learning_starts=100)
CARTPOLE = dict(num_steps=400, eval_every=200, learning_starts=100, buffer_size=400)
BUILDERS = [(ddqn.ddqn_config, ddqn.DDQNConfig, "CartPole-v1", CARTPOLE),
            (ddpg.ddpg_config, ddpg.DDPGConfig, "quadratic_bandit", BANDIT)]


# ------------------------------------------------------------------------- one declaration per field
@pytest.mark.parametrize("builder, cls, env, size", BUILDERS)
def test_the_builder_signature_lists_every_field_with_its_declared_default(builder, cls, env, size):
    params = inspect.signature(builder).parameters
    assert not any(p.kind == p.VAR_KEYWORD for p in params.values())  # no **kw: help() and IDEs see the keys
    for f in fields.declared(cls):
        if f.metadata["internal"]:
            # set by the builder (the env object from its own `env` argument), not a keyword of it
            assert f.name not in params or params[f.name].kind == inspect.Parameter.POSITIONAL_OR_KEYWORD
            continue
        assert params[f.name].kind == inspect.Parameter.KEYWORD_ONLY
        assert params[f.name].default == (None if f.default is dataclasses.MISSING and f.default_factory is
                                           dataclasses.MISSING else f.metadata["shown"])
        assert f.metadata["doc"], f"field {f.name} has no doc"
    # a config built with no keywords holds the signature's defaults (cast to each leaf's dtype)
    cfg = builder(env, **size)
    for name in ("gamma", "num_envs", "batch_size"):
        assert np.asarray(getattr(cfg, name)).item() == pytest.approx(params[name].default)
    assert cfg.gamma.dtype == jnp.float32 and cfg.criterion.dtype == jnp.int32


@pytest.mark.parametrize("cls", [ddqn.DDQNConfig, ddpg.DDPGConfig])
def test_the_docstring_has_an_attributes_line_per_field_from_its_declaration(cls):
    doc = inspect.getdoc(cls)
    section = doc[doc.index("Attributes:"):].splitlines()[1:]
    named = [line.split()[0] for line in section if line.strip()]
    assert named == [f.name for f in fields.declared(cls)]
    lr = next(line for line in section if line.split()[0] in ("lr", "actor_lr"))
    assert "float32 leaf, default 0.0001" in lr and "in (0.0, inf)" in lr  # type, default and check, from one place
    assert "Fields:" in inspect.getdoc(ddqn.ddqn_config) and "num_steps (int (static), default 100000)" in \
        inspect.getdoc(ddqn.ddqn_config)


@pytest.mark.parametrize("builder, cls, env, size", BUILDERS)
def test_every_declared_range_is_checked_by_the_builder_naming_the_field(builder, cls, env, size):
    checked = 0
    for f in fields.declared(cls):
        check = f.metadata["check"]
        if not isinstance(check, fields.within) or f.metadata["internal"]:
            continue
        bad = check.hi + 1.0 if np.isfinite(check.hi) else check.lo - 1.0
        bad = [bad] if f.metadata["shape"] else bad
        with pytest.raises(ValueError, match=f"argument '{f.name}' must lie in"):
            builder(env, **size, **{f.name: bad})
        checked += 1
    assert checked >= 7


@pytest.mark.parametrize("builder, cls, env, size", BUILDERS)
def test_an_unknown_keyword_is_one_line_listing_the_valid_ones(builder, cls, env, size):
    with pytest.raises(ValueError) as e:
        builder(env, **size, learning_rate=1e-3)
    msg = str(e.value)
    assert "'learning_rate'" in msg and "valid: env, " in msg and "num_steps" in msg and "\n" not in msg
    with pytest.raises(ValueError, match="valid: env"):
        builder(env, None, None, None)  # too many positional arguments: the same one line, not a TypeError


def test_lists_on_tuple_fields_become_tuples_so_the_config_stays_hashable():
    cfg = ddpg.ddpg_config("quadratic_bandit", **BANDIT, hidden=[32, 32])  # as --set hidden=[32,32] gives it
    assert cfg.hidden == (32, 32)
    hash(jax.tree_util.tree_structure(cfg))  # static fields are hashed by jit; a list would raise here


# ------------------------------------------------------------------- replace, sweeps and the CLI agree
@fields.config
class MapConfig:
    """A toy config with an α(s) map (the tabular config's shape)."""

    alpha_map: jax.Array = fields.param((0.0, 0.0, 0.0), "an α(s) map", dtype="float32", shape="[S]")
    criterion: jax.Array = fields.param(0, "a criterion", dtype="int32", encode=lambda c: ["a", "b"].index(c)
                                        if isinstance(c, str) else int(c), names=("a", "b"))
    alpha: float = 0.1
    lr: float = 0.0
    horizon: int = fields.param(4, "steps", static=True)
    mode: str = fields.param("a", "a mode", static=True)


def test_replace_broadcasts_a_scalar_on_a_map_and_encodes_names():
    cfg = MapConfig(criterion=jnp.asarray(0, jnp.int32))
    c = cfg.replace(alpha_map=0.5, criterion="b")
    assert c.alpha_map.shape == (3,) and c.alpha_map.dtype == jnp.float32 and np.all(np.asarray(c.alpha_map) == 0.5)
    assert int(c.criterion) == 1 and c.criterion.dtype == jnp.int32
    same = jnp.asarray([0.1, 0.2, 0.3], jnp.float32)
    assert cfg.replace(alpha_map=same).alpha_map is same  # a value of the field's shape and dtype: untouched
    with pytest.raises(ValueError, match="argument 'alpha_map' must be a number"):
        cfg.replace(alpha_map="0.5")
    # fields.replace (dotted paths) coerces through any config, decorated or not (the tabular config)
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.tabular.qlearning import qlearning_config

    mdp, layout = t_cliff_walking()
    q = qlearning_config(mdp, alpha=layout.prior_alpha())
    q2 = fields.replace(q, "alpha", 0.5)
    assert q2.alpha.shape == q.alpha.shape and q2.alpha.dtype == q.alpha.dtype and np.all(np.asarray(q2.alpha) == 0.5)
    q2.check()


def test_the_tabular_config_takes_a_scalar_alpha_on_its_map_and_a_criterion_by_name():
    # cfg.replace(alpha=0.5) on a config built with an α(s) map failed with a shape error in check()
    from ecjax.envs.cliff import t_cliff_walking
    from ecjax.tabular.qlearning import qlearning_config

    mdp, layout = t_cliff_walking()
    cfg = qlearning_config(mdp, alpha=layout.prior_alpha())
    c = cfg.replace(alpha=0.5, criterion="expected")
    c.check()
    assert np.all(np.asarray(c.alpha) == 0.5) and c.alpha.dtype == cfg.alpha.dtype and int(c.criterion) == 1


def test_replace_refuses_what_a_cast_would_silently_change():
    cfg = ddqn.ddqn_config("CartPole-v1", **CARTPOLE)
    with pytest.raises(ValueError, match="argument 'target_period' is an integer leaf"):
        cfg.replace(target_period=10.5)  # jnp.asarray(10.5, int32) would be 10
    with pytest.raises(ValueError, match="argument 'criterion' must be one of"):
        cfg.replace(criterion=1.5)
    assert int(cfg.replace(target_period=20.0).target_period) == 20 and cfg.replace(lr=3e-4).lr.dtype == jnp.float32


def test_a_sweep_over_scalars_on_a_map_runs_the_constant_maps_replace_gives():
    cfg = MapConfig()  # lr = 0: the toy's curve is alpha * t + sum(alpha_map), the same for every key
    res = sweep(toy_run, cfg, grid(alpha_map=[0.1, 0.5]), seeds=1, progress=False)
    assert list(res.axis_column("alpha_map")) == ["0.1", "0.5"]  # labelled by the exact scalar
    for i, a in enumerate([0.1, 0.5]):
        alone = toy_run(cfg.replace(alpha_map=a), jax.random.key(0))
        np.testing.assert_allclose(res.metrics["final"][i], alone["final"], rtol=1e-6)
        assert float(alone["final"]) == pytest.approx(0.3 + 3 * a, rel=1e-6)


def test_scalars_on_an_empty_array_field_are_refused_not_dropped():
    cfg = ddpg.ddpg_config("quadratic_bandit", **BANDIT)  # test_sigmas is empty: [0]
    with pytest.raises(ValueError, match="scalars fill a non-empty array field only"):
        fields.prepare(cfg, grid(test_sigmas=[0.1, 0.2]))
    assert np.asarray(cfg.replace(test_sigmas=0.1).test_sigmas).tolist() == pytest.approx(0.1)  # kept as given


def _spec(*argv):
    import argparse

    ns = argparse.Namespace(config=None, experiment=argv[0], set=[], grid=[], seeds=None, keep=None)
    for a in argv[1:]:
        kind, item = a.split(" ", 1)
        getattr(ns, kind).append(item)
    return cli.resolve(ns)


def test_criterion_names_on_a_cli_grid_are_encoded_and_labelled():
    run, cfg, g = cli.build(_spec("ddpg", "set env=quadratic_bandit", "set num_steps=1000", "set eval_every=500",
                                  "set learning_starts=100", "grid criterion=expected,surrogate"))
    (a,), = fields.prepare(cfg, g).blocks
    assert a.values.tolist() == [1, 2] and a.labels == ("expected", "surrogate")
    assert int(fields.at(cfg, g, 1).criterion) == 2


def test_set_of_an_unknown_key_lists_the_valid_ones_in_one_line(capsys, tmp_path):
    assert cli.main(["sweep", "ddqn", "--set", "env=CartPole-v1", "--set", "bogus=1", "--out", str(tmp_path),
                     "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no key(s) ['bogus']" in err and "valid keys: alpha, alpha_budget" in err and "batch_size" in err
    assert not any(tmp_path.iterdir())


def test_ecjax_list_shows_each_experiment_key_with_type_default_and_doc(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    for name, ex in cli.EXPERIMENTS.items():
        assert f"{name}: {ex.what}" in out
    assert cli.main(["list", "ddqn"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[2:]}
    assert set(rows) == set(cli.EXPERIMENTS["ddqn"].keys())
    assert "float32 leaf" in rows["lr"] and "0.0001" in rows["lr"] and "Adam's learning rate" in rows["lr"]
    assert "required" in rows["env"] and "int (static)" in rows["num_steps"] and "100000" in rows["num_steps"]
    assert cli.main(["list", "cliff-qlearning"]) == 0
    rows = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()[2:]}
    assert "layout" in rows and "mdp" not in rows and "exploration map" in rows["alpha"]  # read from its docstring
    assert cli.main(["list", "nope"]) == 2
    assert "EXPERIMENT must be one of" in capsys.readouterr().err


def test_py_typed_is_shipped():
    assert (ROOT / "ecjax" / "py.typed").is_file()
    text = (ROOT / "pyproject.toml").read_text()
    assert '[tool.setuptools.package-data]' in text and '"py.typed"' in text


# ---------------------------------------------------------------------------------------- start-up
def test_a_brax_config_builds_in_under_a_second_and_makes_its_task_when_first_used():
    import time

    ddpg.ddpg_config("quadratic_bandit", **BANDIT)  # JAX's first arrays (its backend starting) are not the build's
    t = time.perf_counter()
    cfg = ddpg.ddpg_config("ant", backend="positional", **BANDIT)
    assert time.perf_counter() - t < 1.0
    assert cfg.env._key() not in ddpg.NamedTask._made  # nothing loaded: Brax makes the task when train is traced


_DEFERRED_PLOTTING = """
import json, sys
{first}
from ecjax.deep import ddqn
ddqn.ddqn_config("Breakout-MinAtar")
import gymnax.environments.misc.pong as pong
loaded = sorted(m for m in ("seaborn.relational", "matplotlib.figure") if m in sys.modules)
palette = pong.sns.color_palette("cubehelix", 3)  # what Pong's render draws with
import seaborn
print(json.dumps([loaded, len(palette), type(sys.modules["seaborn"]).__name__, seaborn.relplot.__module__]))
"""


@pytest.mark.parametrize("first, loaded", [("", []),
                                           ("import seaborn", ["matplotlib.figure", "seaborn.relational"])])
def test_an_alpha_ddqn_config_defers_gymnax_s_plotting_imports_to_their_first_use(first, loaded):
    # gymnax imports seaborn and pyplot for its render methods alone: 1.5 s of a config's 2 s start-up.
    # Deferred, they load at their first use; imported by the user before, they are left as they were.
    code = _DEFERRED_PLOTTING.format(first=first)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert json.loads(out.stdout) == [loaded, 3, "module", "seaborn.relational"]


def test_a_brax_task_first_made_inside_a_trace_holds_concrete_arrays():
    # A sweep traces train more than once (its memory estimate, then the program); a task made inside the
    # first trace with that trace's tracers in its system broke the second ("compiled for 625 inputs").
    task = ddpg.NamedTask("hopper", backend="positional")
    assert task._key() not in ddpg.NamedTask._made
    jax.jit(lambda x: x + task.observation_size)(1.0)
    leaves = jax.tree_util.tree_leaves(task.make().sys)
    assert leaves and not any(isinstance(x, jax.core.Tracer) for x in leaves)


def _counting_pendulum(monkeypatch):
    """InvertedPendulum's class with its Python ``reset`` and ``step`` counting their calls (traces, under jit)."""
    from brax.envs.inverted_pendulum import InvertedPendulum

    calls = {"reset": 0, "step": 0}
    for name in calls:
        def counted(self, *args, _f=getattr(InvertedPendulum, name), _name=name):
            calls[_name] += 1
            return _f(self, *args)
        monkeypatch.setattr(InvertedPendulum, name, counted)
    return calls


def test_a_ddpg_program_traces_a_brax_task_s_physics_once(monkeypatch):
    # The learner steps and resets envs at several places of one program (acting, test episodes, the reset
    # pool, the reset states' dtypes): each traced Brax's Python physics again, 5 of 16 s of tracing.
    from ecjax.envs import control

    calls = _counting_pendulum(monkeypatch)
    with jax.ensure_compile_time_eval():  # as a config's task is made inside a trace: no physics traced yet
        task = control.make("inverted_pendulum", backend="spring")
    assert calls == {"reset": 0, "step": 0}
    assert task.observation_size == 4 and calls == {"reset": 1, "step": 0}  # read from one abstract trace
    cfg = ddpg.ddpg_config(task, num_steps=64, eval_every=32, learning_starts=32, eval_envs=2, eval_steps=5,
                           test_sigmas=(0.1, 0.3), num_envs=2, reset_every=4, batch_size=16)
    checked = dict(calls)  # the config's checks trace both abstractly, with the default PRNG's key
    jax.jit(jax.vmap(ddpg.train, in_axes=(None, 0))).trace(cfg, jax.random.split(jax.random.key(0), 3))
    assert checked == {"reset": 1, "step": 1} and calls == {"reset": 2, "step": 2}


def test_a_brax_task_s_jitted_physics_is_brax_s_own_computation():
    # The jitted reset and step hold Brax's own jaxprs, which XLA inlines into the learner's program.
    from ecjax.envs import control

    task = control.make("inverted_pendulum", backend="spring")
    state, action = task.abstract_reset(), jax.ShapeDtypeStruct((task.action_size,), jnp.float32)
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    for ours, brax, args in ((task.reset, task.env.reset, (key,)), (task.step, task.env.step, (state, action))):
        outer = jax.make_jaxpr(ours)(*args)
        (call,) = outer.eqns  # one jit call, nothing around it
        assert call.primitive.name == "jit"
        assert str(call.params["jaxpr"]) == str(jax.make_jaxpr(brax)(*args))


@pytest.mark.slow
def test_a_brax_task_s_jitted_physics_is_brax_s_own_bit_for_bit():
    # Inside a learner's program (jitted, as always) the nested jit is inlined: the same numbers.
    from ecjax.envs import control

    task = control.make("inverted_pendulum", backend="spring")
    keys = jax.random.split(jax.random.key(3), 4)
    actions = jax.random.uniform(jax.random.key(4), (6, 4, task.action_size), jnp.float32, -1.0, 1.0)

    def run(reset, step):
        def f(keys, actions):
            st = jax.vmap(reset)(keys)
            return st, jax.lax.scan(lambda st, a: (jax.vmap(step)(st, a),) * 2, st, actions)[1]
        return [np.asarray(x) for x in jax.tree.leaves(jax.jit(f)(keys, actions))]

    got, want = run(task.reset, task.step), run(task.env.reset, task.env.step)
    assert len(got) == len(want) > 10
    for g, w in zip(got, want, strict=True):
        assert g.dtype == w.dtype and np.array_equal(g, w)


def test_a_brax_task_handle_is_the_task_it_names():
    a = ddpg.NamedTask("inverted_pendulum")
    b = ddpg.NamedTask("inverted_pendulum", backend="generalized")  # the default backend, named
    assert a == b and hash(a) == hash(b) and a != ddpg.NamedTask("inverted_pendulum", backend="spring")
    assert describe(a) == {"__object__": "ecjax.deep.ddpg.NamedTask", "backend": "generalized", "kwargs": {},
                           "name": "inverted_pendulum"}
    from ecjax.envs import control

    made = control.make("inverted_pendulum")
    assert (a.observation_size, a.action_size) == (made.observation_size, made.action_size)
    assert a.make() is b.make()  # made once, shared
    assert describe(a)["name"] == "inverted_pendulum" and "env" not in describe(a)  # making it changed nothing
    with pytest.raises(ValueError, match="argument 'backend' must be one of"):
        ddpg.ddpg_config("hopper", backend="physx")


def test_brax_task_handles_share_a_task_only_for_plain_kwargs(monkeypatch):
    """Handles compared by the repr of their kwargs, so two arrays differing only where NumPy abbreviates
    (or two objects named by a reused address) were one task: a jitted train reused the other's program."""
    from ecjax.envs import control

    made = []
    monkeypatch.setattr(control, "make", lambda name, backend=None, **kw: made.append(kw) or object())
    monkeypatch.setattr(ddpg.NamedTask, "_made", {})  # the fakes kept out of the process's cache
    x = np.zeros(2000)
    y = x.copy()
    y[1000] = 1.0
    assert repr(x) == repr(y)  # what the key was made of
    a, b = ddpg.NamedTask("hopper", kwargs={"w": x}), ddpg.NamedTask("hopper", kwargs={"w": y})
    assert a != b and a == a and a != ddpg.NamedTask("hopper", kwargs={"w": x})  # an array: each handle its own
    assert a.make() is a.make() and a.make() is not b.make() and len(made) == 2
    assert a._key() is None and a not in ddpg.NamedTask._made.values()
    plain = [ddpg.NamedTask("hopper", kwargs={"s": v}) for v in (1, 1.0, True, (1, 2.0), "1", 0.0, -0.0)]
    assert len(set(plain)) == 7 and all(p == ddpg.NamedTask("hopper", kwargs={"s": p.kwargs["s"]}) for p in plain)
    assert ddpg.NamedTask("hopper", kwargs={"s": 1}).make() is plain[0].make() and len(made) == 3


@pytest.mark.parametrize("builder, env, kwargs, other", [
    (ddqn.ddqn_config, "CartPole-v1", {}, None),
    (ddqn.ddqn_config, "Breakout-MinAtar", {"use_minimal_action_set": False}, {"use_minimal_action_set": True}),
    (ddqn.ddqn_config, "T-Cliff-Walking", {"gamma": 0.9}, {"gamma": 0.45}),
    (ddpg.ddpg_config, "quadratic_bandit", {"target": (0.1,)}, {"target": (0.05,)}),
    (ddpg.ddpg_config, "linear_quadratic", {"c": 2.0}, {"c": 1.0})])
def test_two_configs_of_one_named_task_have_one_static_structure_so_jit_reuses_its_program(builder, env, kwargs, other):
    # jax.jit keys its traced programs on the static fields, compared with ==: the env object is one of them.
    # Before, each builder call made a new env object (compared by identity) and a new config retraced train.
    structure = lambda kw: jax.tree.structure(builder(env, env_kwargs=kw))
    one, two = structure(kwargs), structure(kwargs)
    assert one == two and hash(one) == hash(two)
    if other is not None:  # other kwargs are another task
        assert structure(other) != one
    from ecjax.envs import gym

    assert gym.make("CartPole-v1")[0] is gym.make("CartPole-v1")[0]
    minimal = lambda v: gym.make("Breakout-MinAtar", use_minimal_action_set=v)[0]  # a value's type is in its key
    assert minimal(True) is minimal(True) and minimal(True) is not minimal(1)
    cliff = lambda **kw: gym.make("T-Cliff-Walking", **kw)[0]
    assert cliff(gamma=0.5) is not cliff(gamma=0.25)
    assert cliff(green_cols=[1]) is not cliff(green_cols=[1])  # a list (not a plain value): made each time


# ----------------------------------------------------------------------------------------- presets
def test_tiny_presets_build_for_every_family_and_refuse_bad_input():
    for fam, cls in (("qlearning", "QLearningConfig"), ("ddqn", "DDQNConfig"), ("ddpg", "DDPGConfig")):
        assert type(presets.tiny(fam)).__name__ == cls
    assert int(presets.tiny("ddqn", criterion="surrogate").criterion) == 2
    assert presets.tiny("ddpg", num_steps=2_000).num_steps == 2_000
    with pytest.raises(ValueError, match="argument 'family' must be one of"):
        presets.tiny("ppo")
    with pytest.raises(ValueError, match="unknown argument"):
        presets.tiny("ddpg", learning_rate=1.0)


@pytest.mark.parametrize("family", ["qlearning", pytest.param("ddqn", marks=pytest.mark.slow),
                                    pytest.param("ddpg", marks=pytest.mark.slow)])
def test_a_tiny_preset_trains_end_to_end(family):
    out = jax.jit(presets.train(family))(presets.tiny(family), jax.random.key(0))
    if family == "ddpg":  # the bandit's optimum is 0: the tiny run gets near it
        assert np.isfinite(out["test_return"]).all() and out["test_return"][-1] > -0.1 and not out["diverged"]
    elif family == "ddqn":  # CartPole: a random policy scores about 20; the tiny run learns something
        assert out["test_return"][-1] > 40 and not out["diverged"]
    else:
        assert np.isfinite(out["v_greedy"]).all() and out["v_greedy"].shape == (11,)


@pytest.mark.slow
def test_the_tiny_ddpg_preset_on_a_brax_task_finishes_its_test_episodes():
    cfg = presets.tiny("ddpg", env="inverted_pendulum")
    assert cfg.max_episode_steps == 100 and cfg.eval_steps == 100 and cfg.num_steps == 2_000
    out = jax.jit(presets.train("ddpg"))(cfg, jax.random.key(0))
    assert np.isfinite(out["test_return"]).all() and not out["diverged"]  # every evaluation ended an episode
