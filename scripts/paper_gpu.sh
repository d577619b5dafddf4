#!/usr/bin/env bash
# The paper's setting end to end on a GPU (issue 12, item 5): VGG-19 on 256-pixel crops, Adam
# 5e-5 halved after 50 of 100 epochs (the `paper` preset of jaxell.nn.train), one network per
# object, on the main job's synthetic LINEMOD objects (~200 training / ~200 test views each),
# then its table and the training throughput (images/s, from every run's metrics.jsonl).
#
#     bash scripts/paper_gpu.sh [extra arguments of experiments.linemod_position]
#
# Needs a CUDA jax (pip install -e . "jax[cuda12]"); refuses to start on a CPU, where the
# `paper` preset would take days. No GPU was lent to the session that wrote it: not yet run.
set -euo pipefail
cd "$(dirname "$0")/.."
python - <<'PY'
import sys

import jax

if jax.default_backend() != "gpu":
    sys.exit(f"scripts/paper_gpu.sh: no GPU (jax backend {jax.default_backend()!r}); "
             "install a CUDA jax or run the cpu preset: python -m experiments.linemod_position")
print("devices:", jax.devices())
PY
out="${JAXELL_PAPER_OUT:-results/linemod_position_paper}"
python -m experiments.linemod_position --preset paper --out "$out" "$@"
python - "$out" <<'PY'
import json
import sys
from pathlib import Path

import numpy as np

rates = {}
for f in sorted(Path(sys.argv[1], "runs").glob("*/metrics.jsonl")):
    rows = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    # The first epoch holds the compilation: the median of the others.
    per = [r["images_per_s"] for r in rows[1:]] or [r["images_per_s"] for r in rows]
    rates[f.parent.name] = float(np.median(per))
for name, r in rates.items():
    print(f"{name}: {r:.1f} training images/s (median epoch)")
if rates:
    print(f"mean over objects: {np.mean(list(rates.values())):.1f} training images/s")
PY
