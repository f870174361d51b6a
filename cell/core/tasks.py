"""The paper's initial-state distribution rho_0 (docs/reference.md §1.2-1.3), seeded and reproducible.

`sample_task(rng, ...)` draws a `Scene`: block counts per type, lengths, the gap (with the
"hard" range), the valley shift. The same seed gives the same scene bit for bit because
every draw comes from the generator passed in (the reference used the global RNG).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cell.core.scene import L, Scene, make_scene

SHORT_RANGE = (0.5 * L, 0.9 * L)
LONG_RANGE = (1.1 * L, 1.25 * L)
DISCRETE_SHORT = (0.10, 0.12, 0.14, 0.16, 0.18)
DISCRETE_LONG = (0.22, 0.24)
D_MIN = 0.15
HEADLINE = dict(n_blocks=7, gap_range=(2.75 * L, 3.75 * L))   # docs/reference.md §8


def d_max(n: int) -> float:
    return 0.1 * (n + 0.5) + (0.05 if n == 5 else 0.0)


def hard_range(n: int) -> tuple:
    return (d_max(n) - 0.2, d_max(n))


def type_counts(n: int) -> tuple:
    """(standard, short, long) for N blocks: floor(N/2) standard, the rest split short/long."""
    std = n // 2
    rest = n - std
    return std, rest // 2, rest - rest // 2


@dataclass
class TaskConfig:
    n_choices: tuple = (3, 5, 7)          # N drawn uniformly from these at every fresh reset
    discrete: bool = False                # lengths from the discrete sets
    reject: bool = True                   # reference: redraw lengths until the gap is spannable
    max_tries: int = 2000
    hard_ratio: dict = field(default_factory=lambda: {3: 0.01, 5: 0.01, 7: 0.01})
    gap_range: tuple | None = None        # overrides the N-dependent range when set (metres)
    shift: float = 0.1                    # valley centre drawn from 0.6 +- shift
    scenes: tuple = ()                    # recorded tasks (Scenes) to mix in ...
    mix: float = 0.0                      # ... with this probability per fresh reset
    lengths: tuple = ()                   # a cell's own blocks: per block a length or (low, high);
                                          # set, it replaces n_choices and the paper's length draw
    headline: float = 0.0                 # with lengths: this share of draws is a headline task
                                          # (retraining on a cell's blocks forgets the paper's)


def task_config_of(tasks, n: int | None = None) -> TaskConfig | None:
    """The TaskConfig of a cell config's [tasks] table (`CellConfig.tasks`), None when unset."""
    if tasks is None or not tasks.given:
        return None
    spec = tuple(tuple(v) if isinstance(v, (list, tuple)) else float(v) for v in tasks.lengths)
    return TaskConfig(n_choices=(len(spec),), gap_range=tuple(tasks.gap), shift=tasks.shift, lengths=spec)


def _spec_lengths(rng: np.random.Generator, spec) -> list:
    return [float(rng.uniform(*v)) if isinstance(v, tuple) else float(v) for v in spec]


def sample_lengths(rng: np.random.Generator, n: int, discrete: bool = False) -> list:
    std, short, long = type_counts(n)
    if discrete:
        s = rng.choice(DISCRETE_SHORT, short)
        lg = rng.choice(DISCRETE_LONG, long)
    else:
        s = rng.uniform(*SHORT_RANGE, short)
        lg = rng.uniform(*LONG_RANGE, long)
    return [L] * std + [float(x) for x in s] + [float(x) for x in lg]


def spannable(lengths, gap) -> bool:
    """The reference's rejection rule: the non-standard blocks laid end to end exceed the
    gap by 2 cm (BCB:31-44)."""
    return sum(x for x in lengths if x != L) - 0.02 > gap


def cannot_span(lengths, gap) -> str | None:
    """Why these blocks can never bridge the gap, or None. Necessary for success: the deck
    above 0.24 m must cover the gap plus 1 mm on each cliff, and no block covers more of it
    than its length (lying) — so all lengths end to end must reach that far."""
    need = gap + 0.002
    total = sum(lengths)
    if total < need:
        return (f"the {len(lengths)} blocks total {total * 100:.1f} cm end to end; the {gap * 100:.1f} cm gap "
                f"needs at least {need * 100:.1f} cm of deck")
    return None


def sample_gap(rng: np.random.Generator, n: int, cfg: TaskConfig) -> float:
    if cfg.gap_range is not None:
        return float(rng.uniform(*cfg.gap_range))
    if rng.random() < cfg.hard_ratio.get(n, 0.0):
        return float(rng.uniform(*hard_range(n)))
    return float(rng.uniform(D_MIN, d_max(n)))


def sample_task(rng: np.random.Generator, cfg: TaskConfig | None = None, n: int | None = None) -> Scene:
    cfg = cfg or TaskConfig()
    if cfg.scenes and cfg.mix > 0 and rng.random() < cfg.mix:
        return cfg.scenes[int(rng.integers(len(cfg.scenes)))].copy()
    if cfg.lengths and cfg.headline > 0 and rng.random() < cfg.headline:
        return sample_task(rng, TaskConfig(n_choices=(HEADLINE["n_blocks"],), gap_range=HEADLINE["gap_range"],
                                           shift=cfg.shift))
    if cfg.lengths:                 # a cell's own blocks: redrawn until they can span the gap at all
        n, gap = len(cfg.lengths), float(rng.uniform(*cfg.gap_range))
        lengths = _spec_lengths(rng, cfg.lengths)
        for _ in range(cfg.max_tries if cfg.reject else 0):
            if cannot_span(lengths, gap) is None:
                break
            lengths = _spec_lengths(rng, cfg.lengths)
        return _scene(rng, cfg, lengths, gap, n)
    n = int(rng.choice(cfg.n_choices)) if n is None else n
    gap = sample_gap(rng, n, cfg)
    lengths = sample_lengths(rng, n, cfg.discrete)
    if cfg.reject:
        for _ in range(cfg.max_tries):
            if spannable(lengths, gap):
                break
            lengths = sample_lengths(rng, n, cfg.discrete)
    return _scene(rng, cfg, lengths, gap, n)


def _scene(rng, cfg: TaskConfig, lengths, gap, n) -> Scene:
    valley = 0.6 + float(rng.uniform(-cfg.shift, cfg.shift))
    scene = make_scene(lengths, gap, valley)
    scene.meta = {"n": n, "gap": gap}
    return scene


def task_from_seed(seed: int, cfg: TaskConfig | None = None, n: int | None = None) -> Scene:
    return sample_task(np.random.default_rng(seed), cfg, n)
