"""numba's cache of the navigation kernel: whether it is on disk, and filling it.

The kernel compiles on first use (30 to 60 s on two cores) and is cached next to its source;
`python3 bootstrap.py install` fills the cache (``python -m services.navigation.kernel_cache``), so
that the first `magstep navigate` and the first live pose come within seconds. Where a compile
still happens (the source changed, another Python), the user is told before it starts.

numba checks a cached function against its own source file only, while the kernel's functions
also hold the layout constants of ``kernel`` and the code of what they call in ``strapdown`` and
``causal``: a change to one of those files leaves the others' caches stale (a crash or wrong
output). ``drop_stale_cache`` removes the cache of all three when any of them changed since it
was filled (a fingerprint of their sources beside the cache), before the kernel first runs.
"""

from __future__ import annotations

import hashlib
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import bulk_decode
from common.ins import kernel
from common.ins.bank import FilterBank
from common.ins.filter import Navigator, NavParams

COMPILE_NOTICE = (
    "compiling the navigation kernel (once per install; 30 to 60 s on two cores, cached after)"
)


JIT_MODULES = ("kernel", "causal", "strapdown", "bank")
"""The modules of common/ins whose functions numba caches, compiled as one unit."""
FINGERPRINT_FILE = "magstep-kernel.sources"


def cache_folder(source: Path) -> Path:
    """Where numba caches the functions of a source file: beside it, or under NUMBA_CACHE_DIR
    (mirroring the source's absolute folder, as numba's user-provided cache locator does)."""
    override = os.environ.get("NUMBA_CACHE_DIR")
    if not override:
        return source.parent / "__pycache__"
    return Path(override) / source.parent.resolve().relative_to(source.parent.resolve().anchor)


def sources_fingerprint(folder: Path) -> str:
    """SHA-256 over the sources of JIT_MODULES in ``folder`` (a missing one counts as empty)."""
    digest = hashlib.sha256()
    for name in JIT_MODULES:
        path = folder / f"{name}.py"
        digest.update(name.encode() + b"\0")
        digest.update(path.read_bytes() if path.exists() else b"")
    return digest.hexdigest()


def drop_stale_cache() -> int:
    """Remove numba's cache files of JIT_MODULES when their sources are not those the cache was
    filled from, and note the current ones; how many files went."""
    source = Path(kernel.__file__)
    folder = cache_folder(source)
    stamp = folder / FINGERPRINT_FILE
    fingerprint = sources_fingerprint(source.parent)
    if stamp.exists() and stamp.read_text().strip() == fingerprint:
        return 0
    removed = 0
    for name in JIT_MODULES:
        for path in [*folder.glob(f"{name}.*.nbi"), *folder.glob(f"{name}.*.nbc")]:
            path.unlink(missing_ok=True)
            removed += 1
    folder.mkdir(parents=True, exist_ok=True)
    stamp.write_text(fingerprint + "\n")
    return removed


def kernel_cached() -> bool:
    """True when numba's index files for the kernel exist (beside it, or under NUMBA_CACHE_DIR
    when set), the newest newer than its source."""
    source = Path(kernel.__file__)
    indexes = list(cache_folder(source).glob(f"{source.stem}.*.nbi"))
    return bool(indexes) and max(p.stat().st_mtime for p in indexes) >= source.stat().st_mtime


def warm_up(notify: Callable[[str], None] | None = None) -> float:
    """Run the kernel and the bulk payload decoder once (compiling or loading them); tells
    ``notify`` first when the kernel will compile. Returns the seconds it took."""
    drop_stale_cache()
    if notify is not None and not kernel_cached():
        notify(COMPILE_NOTICE)
    started = time.monotonic()
    for mag in (False, True):
        navigator = Navigator(NavParams(mag=mag))
        navigator.push_rows(0.0, [0.0, 0.0, 9.8], [0.0, 0.0, 0.0])
        navigator.predict_row()
        navigator.finish_rows()
    bank = FilterBank(NavParams(mag=True), 1, max_rate_hz=100.0, restart_gap_s=2.0,
                      state_period_s=0.5, pair_counts=8)  # fmt: skip
    slot = np.array([bank.take_slot()])
    bank.add_fields(slot, np.zeros(1, dtype=np.int64), np.zeros((1, 3)))
    samples = (
        np.zeros(1),
        np.array([[0.0, 0.0, 9.8]]),
        np.zeros((1, 3)),
        np.zeros(1, dtype=np.int64),
    )
    bank.step(slot, *samples)
    bulk_decode.load()
    return time.monotonic() - started


def main() -> int:
    """Fill the cache, saying so; the exit status."""
    seconds = warm_up(lambda text: print(text, flush=True))
    print(f"navigation kernel ready in {seconds:.1f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
