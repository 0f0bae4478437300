#!/usr/bin/env bash
# Create the peers' virtual environment for benchmarks/peers.py.
#
# imitation 1.0.1 pins gymnasium ~0.29 (and, through it, numpy < 2), which conflicts with the
# gymnasium 1.x / highway-env that maxent-jax uses, so the peers live in their own venv and
# benchmarks/peers.py talks to them through a subprocess (benchmarks/_peer_worker.py).
#
# Usage:  bash benchmarks/setup_peers.sh            # creates .venv-peers/ at the repo root
#         PEERS_VENV=/some/where bash benchmarks/setup_peers.sh
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${PEERS_VENV:-.venv-peers}"
PY="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install --quiet --upgrade pip
# CPU-only torch: this machine's pip finds a "+cpu" torch wheel through its configured
# find-links; TORCH_SPEC overrides (e.g. TORCH_SPEC=torch for the default wheel).
"$VENV/bin/python" -m pip install --quiet "${TORCH_SPEC:-torch==2.13.0+cpu}"
"$VENV/bin/python" -m pip install --quiet "numpy<2" "imitation==1.0.1" "irl-maxent==0.1.0"
"$VENV/bin/python" - <<'PY'
import importlib.metadata as md
from imitation.algorithms import mce_irl  # noqa: F401
from irl_maxent import maxent  # noqa: F401
import numpy, torch
for name in ("imitation", "irl-maxent", "torch", "numpy", "gymnasium"):
    print(f"{name}=={md.version(name)}")
print("peers venv OK")
PY
