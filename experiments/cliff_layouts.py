"""Which T-Cliff-Walking layout does the paper's text describe?  Every candidate, scored against every statement.

The text fixes a 4 x 12 grid, the start, goal, cliff and green cells, and "an impenetrable barrier"
with "the bottleneck state" / "the bottleneck passage between the two sides".  Candidates are every
barrier made of one rectangle, or a rectangle and a one-column stem (T, L and ⊥ shapes), in columns
4-10 (right of the green cells), that leaves one passage one cell high and at most 5 cells long;
barriers that leave the same reachable cells are one candidate.  Each is scored on:

* exact (float64 DP, uniform π0, γ = 0.99):
  ``opt_crosses``  π* goes to the goal;  ``a03_stays_left``  π*_0.3 stays on the left side;
  ``map_crosses``  π*_α(s) crosses, α(s) = 0.1 on the passage and the two states around it, 0.3 elsewhere;
  ``green_pivotal``  without the green reward π*_0.3 would cross (the greens "create the bias");
  ``L_high_at_map``  every cell of the map has L(s) above the median L of the reachable states;
* learning (one sweep over all candidates; Q-learning, Expected and Surrogate α-QL, q = 0, step 0.1,
  ``--steps`` steps): ``finds_goal_e03``  at ε = 0.3 each learner entered the goal in at least ``--found``
  of its runs;  ``bad_at_e01``  at ε = 0.1 at most ``--bad`` of all runs did ("α = ε = 0.1 performed bad").
* the wording: ``one_state``  the passage is a single state (the main text's "bottleneck state").

Candidates are ranked by the exact statements they break, then the learning ones, then the wording; the
candidates tied with the best on all three are rerun at ε = 0.3 with ``--final-seeds`` runs per learner, and
ranked by the share of those runs that find the goal.  Writes ``results/cliff_layouts/`` (the first sweep's
table, ``candidates.json``: every candidate, its picture, values and statements, best first).

    python experiments/cliff_layouts.py                 # about 15 minutes on 2 cores
    python experiments/cliff_layouts.py --seeds 2 --steps 20000 --out /tmp/r   # a quick look
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from ecjax import host  # noqa: E402
from ecjax.dp import alpha as al  # noqa: E402
from ecjax.dp import bounds, operators as bm  # noqa: E402
from ecjax.dp.mdp import uniform_policy  # noqa: E402
from ecjax.envs import cliff  # noqa: E402
from ecjax.sweeps import axis, grid, save, sweep, write_manifest, zipped  # noqa: E402
from ecjax.sweeps.store import save_json  # noqa: E402
from ecjax.sweeps.cli import add_output_arguments, check_output_arguments  # noqa: E402
from ecjax.tabular.qlearning import qlearning_config, train  # noqa: E402

EXACT = ("opt_crosses", "a03_stays_left", "map_crosses", "green_pivotal", "L_high_at_map")
LEARNED = ("finds_goal_e03", "bad_at_e01")
STATEMENTS = EXACT + LEARNED + ("one_state",)
LEARNERS = ("standard", "expected", "surrogate")
#: The cell above the goal and the move into the goal: q there is > 0 once the goal was entered.
GOAL_ENTRY = (cliff.HEIGHT - 2) * cliff.WIDTH + cliff.WIDTH - 1, cliff.DOWN


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=12, help="runs per candidate, learner and ε")
    p.add_argument("--steps", type=int, default=300_000, help="training steps per run (the study's budget)")
    p.add_argument("--found", type=float, default=0.5, help="share of each learner's runs that must find the goal at ε = 0.3")
    p.add_argument("--bad", type=float, default=0.5, help="share of all runs at ε = 0.1 at or below which it 'performed bad'")
    p.add_argument("--max-length", type=int, default=5, help="longest passage counted as 'short'")
    p.add_argument("--final-seeds", type=int, default=64, help="runs per finalist and learner in the tie-break sweep")
    p.add_argument("--batch-size", type=int, default=256, help="agents at a time inside the one call (speed only)")
    add_output_arguments(p, "cliff_layouts")
    a = p.parse_args(argv)
    if a.seeds < 1 or a.final_seeds < 1 or a.steps < 1:
        p.error(f"arguments --seeds, --final-seeds and --steps must be >= 1; got "
                f"{a.seeds}, {a.final_seeds}, {a.steps}")
    if not (0 <= a.bad <= 1 and 0 <= a.found <= 1) or not 1 <= a.max_length <= 10:
        p.error(f"arguments --found, --bad must lie in [0, 1] and --max-length in [1, 10]; got {a.found}, {a.bad}, {a.max_length}")
    check_output_arguments(p, a)
    return a


def _rect(rows, cols) -> frozenset:
    return frozenset((r, c) for r in rows for c in cols)


def _reachable(barrier: frozenset) -> frozenset:
    """The open, non-terminal cells reachable from the start (what the MDP depends on)."""
    open_cells = _rect(range(cliff.HEIGHT), range(cliff.WIDTH)) - barrier
    return cliff.reachable(open_cells) - cliff.CLIFF - {cliff.GOAL}


def barrier_shapes(cols=range(4, 11)):
    """Every rectangle in rows 0-2 and ``cols``, alone or with a one-column stem that touches it; a wall
    with a hole in row 1 (a row-1 passage) is added too."""
    spans = [(a, b) for a in range(3) for b in range(a, 3)]
    col_spans = [(a, b) for a in cols for b in cols if b >= a]
    shapes = set()
    for (r0, r1), (a, b) in itertools.product(spans, col_spans):
        bar = _rect(range(r0, r1 + 1), range(a, b + 1))
        shapes.add(bar)
        shapes.add(_rect((0, 2), range(a, b + 1)))
        for c, (s0, s1) in itertools.product(range(a, b + 1), spans):
            if s1 >= r0 - 1 and s0 <= r1 + 1:
                shapes.add(bar | _rect(range(s0, s1 + 1), (c,)))
    return shapes


def candidates(max_length: int) -> list[frozenset]:
    """Distinct candidate barriers (one per reachable set, the smallest barrier kept), in a fixed order:
    passage row from the cliff up, then length, first column, barrier size."""
    best = {}
    for shape in barrier_shapes():
        p = cliff.find_passage(shape)
        if p is None or len(p) > max_length:
            continue
        key = _reachable(shape)
        if key not in best or (len(shape), sorted(shape)) < (len(best[key]), sorted(best[key])):
            best[key] = shape
    order = lambda b: (-cliff.find_passage(b)[0][0], len(cliff.find_passage(b)), cliff.find_passage(b)[0][1],
                       len(b), sorted(b))
    return sorted(best.values(), key=order)


def _path(P: np.ndarray, pi: np.ndarray, s: int, steps: int = 200) -> list[int]:
    """The states the deterministic policy ``pi`` visits from ``s`` (deterministic moves), until terminal."""
    out = [s]
    for _ in range(steps):
        s = int(np.argmax(P[s, int(np.argmax(pi[s]))]))
        if s in out:  # a loop: the policy stays where it is
            break
        out.append(s)
    return out


def exact_facts(barriers: list[frozenset]) -> list[dict]:
    """The exact statements of every candidate (float64; one vmapped solve per setting)."""
    built = [cliff.t_cliff_walking(layout=b, barrier_states=True, dtype=np.float64) for b in barriers]
    no_green = [cliff.t_cliff_walking(layout=b, barrier_states=True, green_reward=0.0, dtype=np.float64)[0] for b in barriers]
    stack = lambda ms: jax.tree.map(lambda *x: jnp.stack(x), *ms)
    mdps, plain = stack([m for m, _ in built]), stack(no_green)
    maps = jnp.asarray(np.stack([lay.prior_alpha() for _, lay in built]))
    pi0 = uniform_policy(48, 4, jnp.float64)
    opt = jax.vmap(bm.solve)(mdps)
    a03 = jax.vmap(lambda m: al.alpha_optimal(m, 0.3, pi0))(mdps)
    amap = jax.vmap(lambda m, a: al.alpha_optimal(m, a, pi0))(mdps, maps)
    a03_plain = jax.vmap(lambda m: al.alpha_optimal(m, 0.3, pi0))(plain)
    L = jax.vmap(lambda m, v: bounds.lipschitz(m, pi0, v))(mdps, opt.v)
    greedy_v = jax.vmap(bm.policy_evaluation)
    v_a03_greedy, v_map_greedy = greedy_v(mdps, a03.pi), greedy_v(mdps, amap.pi)
    rows = []
    for i, (mdp, lay) in enumerate(built):
        P, s0 = np.asarray(mdp.P), lay.start
        ends = lambda pi: _path(P, np.asarray(pi[i]), s0)
        sides = lambda pi: {lay.side(s) for s in ends(pi)}
        live = [s for s in range(48) if lay.side(s) in ("left", "passage", "right") and s in _reach_idx(lay)]
        map_cells = [s for s in live if maps[i, s] < 0.3]
        rows.append({
            "opt_crosses": ends(opt.pi)[-1] == lay.goal,
            "a03_stays_left": sides(a03.pi) == {"left"},
            "map_crosses": ends(amap.pi)[-1] == lay.goal,
            "green_pivotal": sides(a03.pi) == {"left"} and ends(a03_plain.pi)[-1] == lay.goal,
            "L_high_at_map": bool(np.all(np.asarray(L[i])[map_cells] > np.median(np.asarray(L[i])[live]))),
            "v_star": float(opt.v[i, s0]), "v_a03": float(a03.v[i, s0]), "v_a03_greedy": float(v_a03_greedy[i, s0]),
            "v_map": float(amap.v[i, s0]), "v_map_greedy": float(v_map_greedy[i, s0]),
        })
    return rows


def _reach_idx(lay) -> set[int]:
    reach = _reachable(frozenset(lay.barrier))
    return {i for i, cell in enumerate(lay.cells) if cell in reach}


def learning_sweep(barriers: list[frozenset], labels: list[str], args, eps=(0.1, 0.3), seeds=None, name=None):
    """One sweep: candidates (zipped MDP leaves) × ε × the three learners, q = 0, float32 learners.

    It keeps only whether each run entered the goal (a float32 q read exactly: any entry moves q above 0);
    the values the search scores come from the float64 DP in :func:`exact_facts`."""
    mdps = [cliff.t_cliff_walking(layout=b, barrier_states=True, dtype=np.float32)[0] for b in barriers]
    cand = zipped(*[axis(f"mdp.{f}", np.stack([np.asarray(getattr(m, f)) for m in mdps]), labels=labels)
                    for f in ("P", "r", "terminal")])
    cfg = qlearning_config(mdps[0], alpha=0.3, lr=0.1, q_init=0.0, num_steps=args.steps, eval_every=args.steps,
                           max_episodes=1)
    eps = axis("alpha", np.stack([np.full(48, e) for e in eps]), labels=[str(e) for e in eps])
    run = lambda c, key: {"found": train(c, key)["q"][GOAL_ENTRY] > 0}
    return sweep(run, cfg, grid(cand, eps, criterion=[0, 1, 2]), seeds=seeds or args.seeds, name=name or args.name,
                 batch_size=args.batch_size), cfg


def found_share(res, label: str, eps: str, **where) -> float:
    """The share of a candidate's runs at ε = ``eps`` that entered the goal."""
    return float(np.mean(res.select(**{"mdp.P": label, "alpha": eps, **where}).metrics["found"]))


def learning_facts(res, n: int, args) -> list[dict]:
    rows = []
    for i in range(n):
        share = {e: found_share(res, f"c{i}", e) for e in ("0.1", "0.3")}
        by_learner = {f"found_e03_{c}": found_share(res, f"c{i}", "0.3", criterion=c) for c in LEARNERS}
        rows.append({"finds_goal_e03": min(by_learner.values()) >= args.found, "bad_at_e01": share["0.1"] <= args.bad,
                     "found_e03": share["0.3"], "found_e01": share["0.1"], **by_learner})
    return rows


def describe(barrier: frozenset) -> dict:
    _, lay = cliff.t_cliff_walking(layout=barrier)
    p = lay.passage
    return {"barrier": [list(x) for x in sorted(barrier)], "passage_row": p[0][0], "passage_cols": [p[0][1], p[-1][1]],
            "passage_length": len(p), "one_state": len(p) == 1, "picture": lay.picture().split("\n")}


def statement_key(row: dict) -> tuple[int, int, int]:
    """How many statements a candidate breaks: the exact ones (what the paper reports of its MDP) first, then
    the learning ones (which also depend on learner settings the paper does not give), then the wording."""
    return (sum(not row[s] for s in EXACT), sum(not row[s] for s in LEARNED), int(not row["one_state"]))


def rank_key(row: dict):
    """Statements first; among equals, the share of runs that find the goal at ε = 0.3 (the finalists' sweep)."""
    return (*statement_key(row), -row.get("final_found_e03", row["found_e03"]), int(row["id"][1:]))


def table(barriers, exact, learned) -> list[dict]:
    rows = []
    for i, b in enumerate(barriers):
        row = {"id": f"c{i}", **describe(b), **exact[i], **learned[i]}
        row["satisfied"] = [s for s in STATEMENTS if row[s]]
        row["broken"] = [s for s in STATEMENTS if not row[s]]
        rows.append(row)
    return rows


def finalists(rows: list[dict], barriers, args):
    """The candidates that tie on the statements with the best one, rerun at ε = 0.3 with ``--final-seeds``."""
    best = min(statement_key(r) for r in rows)
    tied = [r for r in rows if statement_key(r) == best]
    res, _ = learning_sweep([barriers[int(r["id"][1:])] for r in tied], [r["id"] for r in tied], args, eps=(0.3,),
                            seeds=args.final_seeds, name=f"{args.name}_finalists")
    for r in tied:
        r["final_found_e03"] = found_share(res, r["id"], "0.3")
        r.update({f"final_found_e03_{c}": found_share(res, r["id"], "0.3", criterion=c) for c in LEARNERS})
    return res


def main(argv=None) -> Path:
    args = parse_args(argv)
    t0 = time.perf_counter()
    barriers = candidates(args.max_length)
    exact = exact_facts(barriers)
    res, cfg = learning_sweep(barriers, [f"c{i}" for i in range(len(barriers))], args)
    rows = table(barriers, exact, learning_facts(res, len(barriers), args))
    final = finalists(rows, barriers, args)
    rows.sort(key=rank_key)
    known = {name: next((r["id"] for r in rows if sorted(map(tuple, r["barrier"])) == sorted(b)), None)
             for name, b in cliff.LAYOUTS.items()}
    out = save(res, args.name, config=cfg, root=args.out, overwrite=True, extra={
        "experiment": "cliff_layouts", "statements": list(STATEMENTS), "thresholds": vars(args),
        "named_layouts": known, "candidates": len(rows), "best": rows[0]["id"],
        "finalists": {"ids": [r["id"] for r in rows if "final_found_e03" in r], "timing": final.timing},
        "script_wall_s": time.perf_counter() - t0})
    save_json(rows, out / "candidates.json")
    write_manifest(out)
    print(f"{len(rows)} candidates, {len(res)} learning agents × {args.steps} steps: compile "
          f"{res.timing['compile_s']:.1f}s, run {res.timing['run_s']:.1f}s; named layouts: {known}")
    for r in rows[:12]:
        print(f"{r['id']:>5} passage row {r['passage_row']} cols {r['passage_cols']}  broken: {r['broken']}  "
              f"found e0.3 {r['found_e03']:.2f} (finalists: {r.get('final_found_e03', float('nan')):.2f}) "
              f"e0.1 {r['found_e01']:.2f}  v* {r['v_star']:.3f} v_0.3 {r['v_a03']:.3f} v_map {r['v_map']:.3f}")
        print("        " + "\n        ".join(r["picture"]))
    print(f"results written to {out}/")
    return out


if __name__ == "__main__":
    host.use_all_cores()  # before any JAX operation: the sweep shards over every core
    main()
