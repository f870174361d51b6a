"""Refinement inside the action grid's bin: a binned instruction names a cell of 9.4 mm in y,
1.6 mm in z and 1.4 degrees in theta; the pose that builds may lie off its centre (a pier a few
millimetres from its joint, a deck that gaps or overlaps its neighbour). Before an instruction
leaves the designer, a few poses inside its bin (and, for y, the neighbouring half bins) are
simulated from the current state in the FAST twin, and the one whose outcome ranks best is sent
as a continuous Placement: a standing bridge first, then the policy's value of the outcome, then
nearness to the bin's centre.

Candidates come in a fixed order (the centre first), so refinement is deterministic; `n` caps the
simulations per instruction (0: the paper's grid) and `budget_s` their time.
"""
from __future__ import annotations

import time

import numpy as np

from cell.designer.spec import N_BINS, THETA_SCALE, Y_SCALE, Z_SCALE, Placement, decode

Y_BIN = 2 * Y_SCALE / (N_BINS - 1)          # m
Z_BIN = 2 * Z_SCALE / (N_BINS - 1)          # m
T_BIN = 2 * THETA_SCALE / (N_BINS - 1)      # rad

# (dy, dz, dtheta) in bins, nearest the centre first: y across its bin and into the neighbours'
# halves (a joint's width is a few millimetres), then z and theta within theirs
OFFSETS = ((0, 0, 0), (0.25, 0, 0), (-0.25, 0, 0), (0.5, 0, 0), (-0.5, 0, 0), (0, 0.5, 0), (0, -0.5, 0),
           (0.75, 0, 0), (-0.75, 0, 0), (0, 0, 0.5), (0, 0, -0.5), (0.25, 0.5, 0), (-0.25, 0.5, 0),
           (0.5, 0.5, 0), (-0.5, 0.5, 0), (1.0, 0, 0), (-1.0, 0, 0))
MAX_REFINE = len(OFFSETS)


def candidates(pl: Placement, n: int) -> list:
    """The first n poses of OFFSETS around pl (pl itself first) -> [(Placement, distance in bins)]."""
    out = []
    for dy, dz, dt in OFFSETS[:max(1, n)]:
        out.append((Placement(pl.index, pl.y + dy * Y_BIN, pl.z + dz * Z_BIN, pl.theta + dt * T_BIN),
                    float(np.sqrt(dy * dy + dz * dz + dt * dt))))
    return out


class Refiner:
    """refine(state, instr) -> (instruction to send, info). `run(jobs, deadline)`: the designer's
    simulator ([(state, instr)] -> (outcomes, exhausted)); `values(obs_list)`: the policy's value
    head (zeros without one); `feasible(state, placement)`: the low level's check (None: all)."""

    def __init__(self, run, values, n: int, budget_s: float | None = 5.0, feasible=None):
        if not 0 <= n <= MAX_REFINE:
            raise ValueError(f"refine: 0..{MAX_REFINE} simulations per instruction, got {n}")
        self.run, self.values, self.n, self.budget_s, self.feasible = run, values, int(n), budget_s, feasible
        self.stats = dict(instructions=0, moved=0, simulations=0, seconds=0.0)

    def refine(self, state, instr):
        pl = instr if isinstance(instr, Placement) else decode(instr) if instr is not None else None
        if self.n <= 1 or pl is None:
            return instr, dict(refined=False)
        t0 = time.monotonic()
        deadline = None if self.budget_s is None else t0 + self.budget_s
        cands = candidates(pl, self.n)
        outcomes, _ = self.run([(state, c) for c, _ in cands], deadline)
        done = [(c, d, o) for (c, d), o in zip(cands, outcomes) if o is not None]
        vals = self.values([o.obs for _, _, o in done])
        ranked = sorted(zip(done, vals), key=lambda x: (not x[0][2].success, -float(x[1]), x[0][1]))
        best = cands[0][0]
        for (c, d, o), _ in ranked:
            if d == 0 or self.feasible is None or self.feasible(state, c):
                best = c
                break
        s = self.stats
        s["instructions"] += 1
        s["simulations"] += len(done)
        s["seconds"] += time.monotonic() - t0
        s["moved"] += best != cands[0][0]
        return best, dict(refined=True, offset_mm=round(1000 * (best.y - pl.y), 2), simulated=len(done))
