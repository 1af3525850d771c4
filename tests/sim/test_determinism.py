"""Lock-step runs are bit-reproducible for a seed, and the seed matters."""

from __future__ import annotations

from tests.sim.conftest import RunSim


def test_same_seed_gives_identical_trajectory(run_sim: RunSim) -> None:
    _, a = run_sim("cone-track", seed=3, name="a")
    _, b = run_sim("cone-track", seed=3, name="b")
    _, c = run_sim("cone-track", seed=4, name="c")
    first = (a / "trajectory.csv").read_bytes()
    assert first == (b / "trajectory.csv").read_bytes()
    assert first != (c / "trajectory.csv").read_bytes()
    assert len(first.splitlines()) > 1000
