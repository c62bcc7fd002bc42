"""What every backend shares: the numba thread guard and the one divergence error."""

import numba
import pytest

from carform_mj import backends, scenario
from carform_mj.rollout import DivergenceError, RolloutError


def test_the_thread_guard_sets_and_restores_numba_threads():
    before = numba.get_num_threads()
    with backends.numba_threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with backends.numba_threads(10**6):  # clipped to the pool numba started
        assert numba.get_num_threads() == numba.config.NUMBA_NUM_THREADS
    with pytest.raises(KeyError), backends.numba_threads(1):
        raise KeyError("restored on the way out too")
    assert numba.get_num_threads() == before
    with backends.numba_threads(None):  # None: numba's setting as it is
        assert numba.get_num_threads() == before


@pytest.mark.parametrize("backend", ["kinematic", "actuated"])
def test_both_closed_loops_stop_with_the_one_divergence_error(backend, monkeypatch):
    module = backends.get(backend)
    monkeypatch.setattr(module, "WORLD_LIMIT", 25.0)  # paper_marching starts at |x| = 30 m
    sc = scenario.load("paper_marching").replace(duration=0.5)
    with pytest.raises(DivergenceError) as info:
        module.simulate(sc)
    (out,) = module.simulate_batch([sc], nthread=1)
    assert isinstance(info.value, RolloutError) and info.value.rollout is not None
    assert type(out) is DivergenceError and str(out) == str(info.value)
