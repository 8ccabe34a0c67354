"""The package's surface: stubs cover the API, and batch calls release the GIL."""

import ast
import threading
import time
from pathlib import Path

import numpy as np

import suncal


def test_stubs_cover_the_api():
    tree = ast.parse((Path(__file__).resolve().parents[1] / "suncal" / "__init__.pyi").read_text())
    stubbed = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    stubbed |= {t.id for n in tree.body if isinstance(n, (ast.AnnAssign,)) for t in [n.target]}
    assert set(suncal.__all__) <= stubbed, set(suncal.__all__) - stubbed
    for name in suncal.__all__:
        assert hasattr(suncal, name)
    for f in (suncal.render, suncal.estimate, suncal.forward, suncal.calibrate, suncal.load_dataset):
        assert f.__doc__, f


def test_batch_work_releases_the_gil():
    s0 = np.tile(suncal.fieldpoints(100, 3, 50.0), (20, 1))
    count = [0]
    done = threading.Event()

    def spin():
        while not done.is_set():
            count[0] += 1

    t = threading.Thread(target=spin)
    t.start()
    time.sleep(0.01)
    try:
        start = count[0]
        t0 = time.perf_counter()
        frames, _ = suncal.render(None, s0, seed=1, backend="cpu")
        suncal.estimate(None, frames, "nlsq", backend="cpu")
        elapsed = time.perf_counter() - t0
        spun = count[0] - start
    finally:
        done.set()
        t.join()
    # Holding the GIL for the whole call would leave the other thread a few switch intervals.
    assert spun > 1000, (spun, elapsed)
