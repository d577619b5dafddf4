"""A tiny synthetic LINEMOD-like dataset shared by the experiment smoke tests (one per process)."""

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

#: The driller's obj_id in jaxell.data.synth (BOP LINEMOD numbering).
DRILLER = 8


@functools.lru_cache(maxsize=1)
def tiny_linemod() -> Path:
    """40 quarter-resolution images of the driller; read-only for the tests."""
    from jaxell.data.synth import generate

    root = Path(tempfile.mkdtemp(prefix="jaxell_tiny_lm_"))
    atexit.register(shutil.rmtree, root, ignore_errors=True)
    generate("linemod", root, objects=["driller"], images=40, scale=0.25, progress=False)
    return root
