"""Shared helpers: the `suncal` CLI (SUNCAL_BIN) to compare every binding call with.

Nothing here skips: a missing CLI or a skipped test fails the run (python/test.sh relies on it).
"""

import csv
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def _bin() -> str:
    b = os.environ.get("SUNCAL_BIN") or str(ROOT / "target" / "debug" / "suncal")
    if not os.access(b, os.X_OK):
        raise RuntimeError(f"SUNCAL_BIN={b} is not an executable: build it with `cargo build --bin suncal`")
    return b


class Cli:
    """Runs the CLI (with --force and the CPU backend where it has one) and reads its CSVs."""

    def __init__(self, exe: str):
        self.exe = exe

    def run(self, *args, ok=True):
        p = subprocess.run([self.exe, "--force", *map(str, args)], capture_output=True, text=True)
        if ok and p.returncode != 0:
            raise AssertionError(f"suncal {' '.join(map(str, args))} failed:\n{p.stderr}")
        return p

    def error(self, *args) -> str:
        """The one-line message of a failing command (what follows `error: `)."""
        p = self.run(*args, ok=False)
        assert p.returncode != 0, f"suncal {args} should have failed"
        lines = [l for l in p.stderr.splitlines() if l.startswith("error: ")]
        assert len(lines) == 1, p.stderr
        return lines[0][len("error: "):]


def read_csv(path):
    """A CSV as a dict of column -> list of strings."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return {k: [r[k] for r in rows] for k in (rows[0].keys() if rows else [])}


def num(cells):
    """CSV cells as float64 (empty cells NaN); the CLI writes shortest round-trip floats."""
    return np.array([float(c) if c != "" else math.nan for c in cells])


def write_sun_csv(path, s0):
    with open(path, "w") as f:
        f.write("id,s0x,s0y,s0z\n")
        for i, s in enumerate(s0):
            f.write(f"{i},{float(s[0])!r},{float(s[1])!r},{float(s[2])!r}\n")


def same(a, b):
    """Equal element for element, NaN equal to NaN."""
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape, (a.shape, b.shape)
    both_nan = np.isnan(a) & np.isnan(b) if a.dtype.kind == "f" else np.zeros(a.shape, bool)
    bad = ~((a == b) | both_nan)
    assert not bad.any(), f"{bad.sum()} of {a.size} differ; first at {np.argwhere(bad)[0]}: {a[bad][0]} vs {b[bad][0]}"


@pytest.fixture(scope="session")
def cli():
    return Cli(_bin())


@pytest.fixture(scope="session")
def suns():
    """120 truth sun vectors over the field of view, with a few that give no answer."""
    import suncal

    s = suncal.fieldpoints(112, 5, 66.0)
    extra = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.05], [0.3, -0.2, 1.0], [0.01, 0.02, 1.0],
                      [0.9, 0.9, 0.3], [0.0, 0.6, 1.0], [-0.5, 0.1, 1.0], [0.2, 0.2, 2.0]])  # fmt: skip
    return np.vstack([s, extra])


def pytest_sessionfinish(session, exitstatus):
    rep = session.config.pluginmanager.get_plugin("terminalreporter")
    if rep is not None and rep.stats.get("skipped"):
        rep.write_line("python/tests: a test was skipped; skips count as failures here", red=True)
        session.exitstatus = 1
