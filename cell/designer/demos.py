"""Demonstration restarts: partial bridges from the scripted designer as training start states.

A departure from the paper (docs/status.md, #4/#8). The learned designer closes gaps up to
about 0.45 m with decks on the cliff tops and nothing wider (docs/frontier.json): wider gaps
need piers standing in the valley, a state its own exploration has never reached, so no reward
and no value ever points there. Here the scripted designer builds wide tasks with the policy's
own action bins (`Scripted(quantize=True)`: every step is an action the policy can take), and
the state before every step after the first becomes a start state: the policy practises
finishing bridges whose piers already stand, and the value of those states can then pull
earlier steps towards them (a reverse curriculum from one demonstration per task).

Only builds that stand at the end are kept. The pool is a pure function of (seed, tasks, Ns),
so a resumed run rebuilds the same one instead of storing it.
"""
from __future__ import annotations

import numpy as np

from ..tasks import TaskConfig, sample_task
from .search import as_state

DEMO_NS = (5, 7)              # the Ns whose hard gap ranges (0.40-0.60, 0.55-0.75 m) need piers


def demo_states(n_tasks: int, seed: int = 0, ns=DEMO_NS) -> tuple[list, dict]:
    """-> (World state vectors, summary). Tasks are drawn from the hard gap range of each N
    in turn; every state before step 2.. of a standing quantized scripted build is kept."""
    from .baselines import Scripted
    rng = np.random.default_rng([seed, 11])
    states, built, steps = [], 0, []
    with Scripted(quantize=True) as designer:
        for i in range(int(n_tasks)):
            n = ns[i % len(ns)]
            scene = sample_task(rng, TaskConfig(n_choices=(n,), hard_ratio={n: 1.0}), n=n)
            r = designer.design(as_state(scene))
            if not r.success or len(r.states) < 2:
                continue
            built += 1
            steps.append(len(r.states))
            states += [np.asarray(s, np.float64).copy() for s in r.states[1:]]
    return states, dict(tasks=int(n_tasks), built=built, states=len(states),
                        mean_steps=float(np.mean(steps)) if steps else 0.0, ns=list(ns))
