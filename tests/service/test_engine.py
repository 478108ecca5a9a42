"""The engine in process: what it does with a product state it cannot continue from."""

from __future__ import annotations

import math

import pytest
from koopline.service.contracts import MeasurementRequest
from koopline.service.runtime import ServiceRuntime
from koopline.service.settings import ServiceSettings
from koopline.service.state import Commit
from servicekit import stage_inputs


@pytest.fixture(scope="module")
def runtime(toy_registry, solver_cache):
    mp = pytest.MonkeyPatch()
    mp.setenv("KOOPLINE_SOLVER_CACHE", str(solver_cache))
    rt = ServiceRuntime(ServiceSettings(auth="off", model_store=toy_registry))
    rt.start()
    rt._loader.join()
    assert rt.is_ready(), rt.slot.last_error
    yield rt
    rt.close()
    mp.undo()


def _post(rt, k: int, pid: str):
    return rt.engine.post(k, MeasurementRequest(product_id=pid, measurements=stage_inputs(k, 0.3)))


@pytest.mark.parametrize("latent", [[math.nan, 0.0], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]],
                         ids=["not finite", "wrong length"])
def test_an_unusable_stored_latent_is_recomputed_from_the_stored_measurements(runtime, latent):
    """Stored state damaged (another writer, a hand-edited Redis key): the latent is replayed
    from the stage's stored measurements, so the answer is the one an intact product gets."""
    _post(runtime, 1, f"intact-{len(latent)}")
    want = _post(runtime, 2, f"intact-{len(latent)}").response
    pid = f"damaged-{len(latent)}"
    _post(runtime, 1, pid)
    state, rev = runtime.store.load("default", pid)
    n = len(state.latent)
    bad = (latent * n)[:n] if len(latent) == 2 else latent  # NaN at the right length
    assert runtime.store.commit(Commit(state.model_copy(update={"latent": bad}), rev, 1, {}))
    got = _post(runtime, 2, pid).response
    assert not got.fallback and got.solver.status == want.solver.status
    assert got.commands.keys() == want.commands.keys()
    for j, cmds in want.commands.items():
        for name, c in cmds.items():
            assert got.commands[j][name].delta == pytest.approx(c.delta, rel=1e-9, abs=1e-12)
