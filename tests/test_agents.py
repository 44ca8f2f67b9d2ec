"""Agents as outputs: sweep(keep=...) returns each agent's final state, save writes it, load reads it back."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from ecjax.sweeps import agent_keys, agents, grid, load, save, sweep, verify
from ecjax.sweeps.store import write_manifest
from helpers import ToyConfig, toy_agent_run, toy_run, toy_state

SCRIPT = Path(__file__).with_name("scripts") / "agents_devices.py"
GRID = grid(alpha=[0.1, 0.2, 0.3])


def kept(**kw):
    return sweep(toy_agent_run, ToyConfig(), GRID, seeds=2, keep=("params", "opt"), **kw)


def test_kept_parts_come_back_per_row_as_each_agent_alone_would_give_them():
    res = kept()
    w = res.agents["params"]["dense"]["w"]
    assert w.shape == (6, 4) and res.agents["opt"] == {"0": {}, "1": {"mu": res.agents["opt"]["1"]["mu"]}}
    assert "params" not in res.metrics and "final" in res.metrics  # metrics stay as they were
    keys, alone_state = agent_keys(res.seeds, res.key_hash), jax.jit(toy_state)
    for i in range(len(res)):
        alone, _ = alone_state(ToyConfig(alpha=res.axes["alpha"][i]), keys[i])
        np.testing.assert_allclose(w[i], alone.params["dense"]["w"], rtol=1e-6)
        np.testing.assert_allclose(res.agent(i)["params"]["dense"]["b"], res.axes["alpha"][i] + np.zeros(2),
                                   rtol=1e-6)
    # the same agents in chunks of 2, and their metrics unchanged by keeping them
    chunked = kept(chunk_size=2)
    assert np.array_equal(chunked.agents["params"]["dense"]["w"], w)
    plain = sweep(toy_agent_run, ToyConfig(), GRID, seeds=2)
    assert all(np.array_equal(plain.metrics[k], res.metrics[k]) for k in plain.metrics)
    # select() slices the agents with the rows
    sub = res.select(alpha=0.2)
    assert np.array_equal(sub.agents["params"]["dense"]["w"], w[2:4])


def test_a_run_without_a_declared_state_keeps_metrics_which_leave_the_table():
    res = sweep(toy_run, ToyConfig(), GRID, seeds=2, keep=("curve",))
    assert "curve" not in res.metrics and res.agents["curve"].shape == (6, 4)
    plain = sweep(toy_run, ToyConfig(), GRID, seeds=2)
    assert np.array_equal(plain.metrics["curve"], res.agents["curve"])


def test_resumed_sweeps_keep_their_agents_and_a_resume_without_keep_is_another_sweep(tmp_path):
    first = kept(chunk_size=2, resume=tmp_path / "r")
    again = kept(chunk_size=2, resume=tmp_path / "r")
    assert again.timing["chunks_run"] == 0 and np.array_equal(again.agents["params"]["dense"]["w"],
                                                               first.agents["params"]["dense"]["w"])
    with pytest.raises(ValueError, match="different sweep"):  # chunks holding agents are not a keep-less sweep's
        sweep(toy_agent_run, ToyConfig(), GRID, seeds=2, chunk_size=2, resume=tmp_path / "r")


def test_save_and_load_round_trip_the_agents_in_flax_msgpack(tmp_path):
    res = kept()
    out = save(res, "toy", root=tmp_path)
    files = sorted(verify(out)["files"])
    assert "agents/params.msgpack" in files and "agents/opt.msgpack" in files
    back = load(out)
    assert jax.tree.structure(back.agents) == jax.tree.structure(res.agents)
    assert all(jax.tree.leaves(jax.tree.map(np.array_equal, back.agents, res.agents)))
    assert back.agents["opt"]["0"] == {}  # empty entries (optax's EmptyState) survive
    from flax import serialization  # readable without ecjax

    raw = serialization.msgpack_restore((out / "agents" / "params.msgpack").read_bytes())
    assert np.array_equal(raw["dense"]["w"], res.agents["params"]["dense"]["w"])
    assert list(load(out, agents=["opt"]).agents) == ["opt"] and load(out, agents=False).agents == {}
    restored = agents.restore(toy_state(ToyConfig(), jax.random.key(0))[0].opt, back.agent(0)["opt"])
    assert isinstance(restored, tuple) and restored[0] == ()
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["agents"]["parts"]["params"]["dense.w"] == [[4], res.agents["params"]["dense"]["w"].dtype.str]


def test_a_damaged_or_edited_agent_file_is_refused(tmp_path):
    out = save(kept(), "toy", root=tmp_path)
    f = out / "agents" / "params.msgpack"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0xFF
    f.write_bytes(bytes(data))
    for read in (verify, load):
        with pytest.raises(ValueError, match="agents/params.msgpack does not match its manifest"):
            read(out)
    # a file consistent with the manifest but not with the metadata's shapes
    from flax import serialization

    f.write_bytes(serialization.msgpack_serialize({"dense": {"w": np.zeros((6, 3)),
                                                             "b": np.zeros((6, 2))}}))
    write_manifest(out)
    with pytest.raises(ValueError, match="does not match metadata.json .leaf 'dense.w'"):
        load(out)
    assert load(out, agents=["opt"]).agents["opt"]["1"]["mu"].shape == (6, 2)


@pytest.mark.parametrize("keep, match", [
    ("params", "sequence of part names"), (("params", "params"), "twice"), (("a/b",), "not part names"),
    (("nope",), r"has no part\(s\) \['nope'\]; its parts are \['params', 'opt', 'steps'\]"),
])
def test_bad_keep_is_refused_before_any_work(keep, match):
    with pytest.raises(ValueError, match=match):
        sweep(toy_agent_run, ToyConfig(), GRID, keep=keep)


def test_bad_agents_arguments_of_load_and_result(tmp_path):
    out = save(kept(), "toy", root=tmp_path)
    with pytest.raises(ValueError, match=r"keeps no part\(s\) \['nope'\]"):
        load(out, agents=["nope"])
    with pytest.raises(ValueError, match="argument 'agents'"):
        load(out, agents="params")
    with pytest.raises(ValueError, match="argument 'row'"):
        load(out).agent(6)
    with pytest.raises(ValueError, match="holds no agents"):
        sweep(toy_run, ToyConfig(), GRID).agent(0)


def test_agents_sharded_over_two_devices_are_the_one_device_agents(tmp_path):
    """In a fresh process with 2 forced host devices (each device's block as one device would run it)."""
    subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], check=True, timeout=300)
    with np.load(tmp_path / "w.npz") as z:
        two = z["w"]
    one = kept(chunk_size=2).agents["params"]["dense"]["w"]
    assert two.shape == one.shape and np.array_equal(two, one)
