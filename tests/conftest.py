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
def load_bench(monkeypatch):
    """A loader of a benchmark script as a module, ``load_bench("contacts.py", "contacts_bench")``:
    the scripts import their sibling ``_common`` (the folder goes on ``sys.path`` for the test) and
    some pin BLAS threads on import (the pins are undone after the test)."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        monkeypatch.setenv(var, os.environ.get(var, "1"))
    monkeypatch.syspath_prepend(str(BENCH))

    def load(filename: str, name: str | None = None):
        spec = importlib.util.spec_from_file_location(name or Path(filename).stem, BENCH / filename)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def contacts_bench(load_bench):
    """``benchmarks/contacts.py`` imported as a module."""
    return load_bench("contacts.py", "contacts_bench")
