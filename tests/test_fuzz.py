"""A few hundred fuzz cases of every parser that takes outside input (``make fuzz`` runs 10,000 each).

Every case must end accepted or refused with a clear error; a traceback or a hang fails the test and
prints the case index and seed, which ``python -m fuzz --only NAME --seed S --first I --cases 1``
reproduces alone.
"""

from __future__ import annotations

import pytest

from fuzz.core import run_target
from fuzz.targets import TARGETS

CASES = 200


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_no_traceback_and_no_hang(name):
    target = TARGETS[name]()
    res = run_target(target, CASES, seed=1)
    assert res.tracebacks == 0 and res.hangs == 0, res.first_failures
    assert res.cases == CASES == res.accepted + res.clear_errors
    # the generator must reach the parser's refusals, else the target tests nothing
    assert res.clear_errors > 0
