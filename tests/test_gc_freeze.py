"""`wynda serve` parks the fleet's long-lived objects out of the garbage collector's full
collections (`service._app._freeze_long_lived`), again each time the fleet has grown by 5 %."""

from __future__ import annotations

import gc

from service._app import _freeze_long_lived


def test_freezes_at_start_and_again_only_after_growth() -> None:
    try:
        gc.unfreeze()
        assert _freeze_long_lived(-1, 1000) == 1000  # at start: always
        frozen = gc.get_freeze_count()
        assert frozen > 0
        assert _freeze_long_lived(10_000, 10_499) == 10_000  # < 5 %: nothing done
        assert _freeze_long_lived(10, 109) == 10  # small fleets: at least 100 more plants
        assert _freeze_long_lived(10_000, 10_500) == 10_500
        assert _freeze_long_lived(10, 110) == 110
    finally:
        gc.unfreeze()  # the rest of the suite runs with an ordinary collector
    assert gc.get_freeze_count() == 0
