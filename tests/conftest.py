import importlib.util
import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

#: the benchmark scripts' folder
BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def contacts_bench(monkeypatch):
    """``benchmarks/contacts.py`` imported as a module (its BLAS thread pins undone after the test)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # the script pins them on import
        monkeypatch.setenv(var, os.environ.get(var, "1"))
    monkeypatch.syspath_prepend(str(BENCH))
    spec = importlib.util.spec_from_file_location("contacts_bench", BENCH / "contacts.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
