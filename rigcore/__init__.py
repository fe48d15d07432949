"""The rig's shared core: model, controllers, simulator, messages, service runtime.

numba caches compiled code per source file, but a compiled caller (the simulator's loop) embeds the
callees it was compiled with (the cascade, the plant) and its cache entry does not notice when *their*
file changes. The cache therefore lives in a directory named after a hash of every compiled module's
source, so a change anywhere in the core recompiles everything once instead of running stale code.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

_COMPILED_MODULES = ("model.py", "gains.py", "path.py", "cascade.py", "lab.py", "sim.py", "roa.py", "footprint.py")


def _numba_cache_dir() -> str:
    here = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for name in _COMPILED_MODULES:
        h.update((here / name).read_bytes())
    return str(here.parent / ".cache" / "numba" / h.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
