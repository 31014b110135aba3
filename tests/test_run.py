"""The I/O-free run (coordinator/run.py), driven in-process as the coordinator drives it:
stop inside a generation, checkpoint what it has, resume from the checkpoint's bytes, and end
on the same CMA mean as an uninterrupted run -- no Zenoh, no monkeypatching."""

from __future__ import annotations

import numpy as np

from dualm.common.config import EvolutionConfig
from dualm.common.wire import Result
from dualm.coordinator.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from dualm.coordinator.evolution import Evolution
from dualm.coordinator.run import EvolutionRun

CFG = EvolutionConfig(popsize=6, episodes=2, sigma0=0.5, generations=5, held_out_every=2,
                      held_out_episodes=2, seed=3)
N = 7
TARGET = np.linspace(-1.0, 1.0, N)


def result(run: EvolutionRun, key) -> Result:
    """A deterministic 'episode': return = -distance of the task's params to TARGET, minus a
    little per-seed noise (so episodes of one candidate differ)."""
    task = run.current.task(key)
    noise = (task.seed % 97) / 970.0
    return Result(key[0], key[1], key[2], -float(np.sum((task.params - TARGET) ** 2)) - noise,
                  100, False, 1.0)


def fresh() -> EvolutionRun:
    return EvolutionRun("r", {"n_params": N}, CFG, Evolution(N, CFG))


def finish(run: EvolutionRun) -> list:
    """Run generations to the cap (a resumed generation's kept results are not redone)."""
    closed = []
    while run.finished(None) is None:
        gen, done = run.begin()
        for key in gen.task_keys():
            if key not in done:
                gen.accept(result(run, key))
        closed.append(run.close(elapsed_s=1.0))
    return closed


def test_an_uninterrupted_run_approaches_the_target_and_counts_its_episodes():
    run = fresh()
    closed = finish(run)
    assert [c.generation.index for c in closed] == list(range(5))
    assert run.evaluations == 5 * CFG.popsize * CFG.episodes
    assert [c.held_out is not None for c in closed] == [True, False, True, False, True]
    assert closed[0].validated is not None  # the first validation score is the best so far
    assert closed[-1].checkpoint.generation == 5 and closed[-1].checkpoint.evaluations == 60
    start = float(np.sum(TARGET ** 2))  # x0 = 0
    assert float(np.sum((run.evo.mean - TARGET) ** 2)) < start


def test_stop_inside_a_generation_then_resume_from_the_checkpoint_is_identical(tmp_path):
    reference = fresh()
    finish(reference)

    run = fresh()
    gen, _ = run.begin()
    for key in gen.task_keys()[:5]:  # five results in, then the coordinator stops
        gen.accept(result(run, key))
    save_checkpoint(tmp_path, run.checkpoint(elapsed_s=2.0, partial=True))
    ckpt: Checkpoint = load_checkpoint(sorted((tmp_path / "checkpoints").iterdir())[-1])
    assert ckpt.generation == 0 and len(ckpt.partial) == 5

    resumed = EvolutionRun("r", {"n_params": N}, CFG,
                           Evolution.from_state_bytes(ckpt.evolution_state, N, CFG), ckpt)
    np.random.set_state(ckpt.numpy_rng_state)
    gen, done = resumed.begin()
    assert len(done) == 5 and resumed.elapsed_before == 2.0
    for key in [k for k in gen.task_keys() if k not in done]:
        gen.accept(result(resumed, key))
    resumed.close(elapsed_s=3.0)
    finish(resumed)
    assert np.array_equal(resumed.evo.mean, reference.evo.mean)
    assert resumed.evaluations == reference.evaluations
    assert resumed.best_validated == reference.best_validated
