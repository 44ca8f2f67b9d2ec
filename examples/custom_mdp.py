"""Your own finite MDP: the exact α-optimal solution (ecjax.dp), then the tabular learners on it.

The MDP is a ledge and a detour. From the start, "short" steps onto a ledge next to a cliff, where
"forward" reaches the goal (+1) and "down" falls (−1); "long" takes a safe detour of two more steps
to the same goal. Without exploration the ledge is optimal (the goal is one step nearer); an agent
that keeps exploring with α = 0.3 falls off the ledge too often, so its α-optimal policy takes the
detour. Q-learning learns the first, Expected and Surrogate α-Q-learning the second.

    python examples/custom_mdp.py            # 200,000 steps, 16 seeds per learner
    python examples/custom_mdp.py --tiny     # 20,000 steps, 4 seeds (what the test suite runs)
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from ecjax.dp import alpha_bias_bound, alpha_optimal, finite_mdp, lipschitz, solve, uniform_policy
from ecjax.sweeps import grid, sweep
from ecjax.tabular import qlearning

START, LEDGE, DETOUR_1, DETOUR_2, END = range(5)     # END is terminal (absorbing, zero reward)
SHORT, LONG = 0, 1                                    # the actions at the start
FORWARD, DOWN = 0, 1                                  # ... and elsewhere


def ledge_mdp(gamma: float = 0.9):
    S, A = 5, 2
    P = np.zeros((S, A, S))
    r = np.zeros((S, A))
    P[START, SHORT, LEDGE] = P[START, LONG, DETOUR_1] = 1.0
    P[LEDGE, :, END] = 1.0
    r[LEDGE, FORWARD], r[LEDGE, DOWN] = 1.0, -1.0         # the goal, the cliff
    P[DETOUR_1, :, DETOUR_2] = 1.0                        # the detour is safe: every action moves on
    P[DETOUR_2, :, END] = 1.0
    r[DETOUR_2, :] = 1.0
    P[END, :, END] = 1.0
    p0 = np.eye(S)[START]
    # finite_mdp checks shapes and rows of P, and makes the terminal state absorbing with zero reward.
    return finite_mdp(P, r, gamma, terminal=np.eye(S, dtype=bool)[END], p0=p0, dtype=np.float32)


@jax.jit  # one compiled call: the solvers' loops run op by op (slowly) outside jit
def _solve(mdp, alpha):
    pi0 = uniform_policy(mdp.num_states, mdp.num_actions, mdp.r.dtype)
    opt = solve(mdp)
    sol = alpha_optimal(mdp, alpha, pi0)
    L = lipschitz(mdp, pi0, opt.v)
    return opt, sol, alpha_bias_bound(jnp.max(L), alpha, mdp.gamma)


def exact(mdp, alpha: float) -> dict:
    opt, sol, bound = _solve(mdp, jnp.asarray(alpha, mdp.r.dtype))
    return {
        "v_star": float(opt.v[START]),
        "v_alpha": float(sol.v[START]),                     # the value of π^α(π*_α, π0): acting while exploring
        "pi_star": int(jnp.argmax(opt.pi[START])),
        "pi_alpha": int(jnp.argmax(sol.pi[START])),
        "bias": float(jnp.max(opt.v - sol.v)),              # ‖v* − v*_α‖∞
        "bias_bound": float(bound),                         # αL/(1−γ)
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tiny", action="store_true", help="a few seconds: fewer steps and seeds")
    p.add_argument("--alpha", type=float, default=0.3)
    args = p.parse_args(argv)
    steps, seeds = (20_000, 4) if args.tiny else (200_000, 16)

    mdp = ledge_mdp()
    ex = exact(mdp, args.alpha)
    names = {SHORT: "short (the ledge)", LONG: "long (the detour)"}
    print(f"exact, α = {args.alpha}: v*(start) = {ex['v_star']:.4f}, π* takes {names[ex['pi_star']]}; "
          f"v*_α(start) = {ex['v_alpha']:.4f}, π*_α takes {names[ex['pi_alpha']]}")
    print(f"bias ‖v* − v*_α‖ = {ex['bias']:.4f} ≤ αL/(1−γ) = {ex['bias_bound']:.4f}")

    # The learners: one config, the criterion a sweep axis (three algorithms in one compiled call).
    # max_episode_steps caps an episode; this MDP's episodes end after 2 or 3 steps anyway.
    cfg = qlearning.qlearning_config(mdp, alpha=args.alpha, lr=0.1, num_steps=steps, eval_every=steps // 10,
                                     max_episode_steps=10)
    # Criteria by their table labels: select() matches labels, and Q-learning's is "standard".
    res = sweep(qlearning.train, cfg, grid(criterion=["standard", "expected", "surrogate"]), seeds=seeds)
    print(f"\nafter {steps:,} steps, {seeds} seeds each (exact values at the start, mean ± 90% t-interval):")
    print(res.summary(["v_greedy", "v_mix"]).to_string(index=False))

    # Which way each learner's greedy policy goes at the start: argmax of its table there.
    # Expected learns the mixture's q (its `q`), Surrogate the q of M_α (its `q_alpha`).
    takes = {}
    for name in ("standard", "expected", "surrogate"):
        sel = res.select(criterion=name)
        table = sel.metrics["q_alpha" if name == "surrogate" else "q"]
        choice = np.argmax(np.asarray(table)[:, START, :], axis=-1)
        assert len(choice) == seeds, f"select(criterion={name!r}) matched {len(choice)} rows"
        takes[name] = float(np.mean(choice == LONG))
        print(f"{name:>10}: takes the detour in {takes[name]:.0%} of runs")
    return {**ex, "detour_share": takes}


if __name__ == "__main__":
    main()
