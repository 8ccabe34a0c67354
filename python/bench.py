"""Binding overhead: calls/s and frames/s of render and estimate through Python against the CLI
on the same work (issue 16).

    python python/bench.py --cli target/release/suncal --sizes 1000,100000 --backend cpu

For each size N: the Python call on N frames (arrays in memory) against the CLI on the same N
frames (process start, the sun CSV or the dataset directory read, the outputs written), each the
best of `--repeat` runs; and the per-call cost of one-frame calls (the fixed overhead of a call).
Compare a wheel and a CLI built with the same cargo profile. Prints a Markdown table.
"""

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

# Run from the source tree, python/ (this file's folder) would shadow the installed package.
_here = os.path.dirname(os.path.abspath(__file__))
sys.path = [p for p in sys.path if os.path.abspath(p or ".") != _here]
import suncal  # noqa: E402


def run(cmd):
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{p.stderr}")


def best(f, repeat):
    t = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cli", default=os.environ.get("SUNCAL_BIN", "target/release/suncal"))
    ap.add_argument("--sizes", default="1000,100000")
    ap.add_argument("--backend", default="cpu")
    ap.add_argument("--algorithm", default="nlsq")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--small-calls", type=int, default=200, help="one-frame calls timed for the per-call cost")
    a = ap.parse_args()
    sensor = suncal.Sensor.default()
    print(f"backend {a.backend}: {suncal.backend_info(a.backend)}; CLI {a.cli}; best of {a.repeat}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(float(s)) for s in a.sizes.split(",")]:
            s0 = suncal.fieldpoints(n, max(1, min(40, int(np.sqrt(n) / 3))), 60.0)
            sun = os.path.join(tmp, f"sun{n}.csv")
            with open(sun, "w") as f:
                f.write("id,s0x,s0y,s0z\n")
                for i, s in enumerate(s0):
                    f.write(f"{i},{float(s[0])!r},{float(s[1])!r},{float(s[2])!r}\n")
            out = os.path.join(tmp, f"set{n}")
            frames = None

            def py_render():
                nonlocal frames
                frames, _ = suncal.render(sensor, s0, seed=1, backend=a.backend)

            def cli_render():
                run([a.cli, "--force", "render", "--sun", sun, "--seed", "1", "--backend", a.backend, "--out", out])

            def py_estimate():
                suncal.estimate(sensor, frames, a.algorithm, backend=a.backend)

            def cli_estimate():
                run([a.cli, "--force", "estimate", "--dataset", out, "--algorithm", a.algorithm,
                     "--backend", a.backend, "--out", os.path.join(tmp, "e.csv")])  # fmt: skip

            py_render()  # warm: engine resolved, pages touched
            for stage, py, cli in (("render", py_render, cli_render), ("estimate", py_estimate, cli_estimate)):
                tp, tc = best(py, a.repeat), best(cli, a.repeat)
                rows.append((stage, n, 1 / tp, n / tp, 1 / tc, n / tc))
                print(f"{stage:8s} N={n:>7d}: python {tp:8.3f} s ({n / tp:10.0f} frames/s), "
                      f"cli {tc:8.3f} s ({n / tc:10.0f} frames/s)", flush=True)  # fmt: skip
        one = np.array([[0.0, 0.0, 1.0]])
        f1, _ = suncal.render(sensor, one, seed=1, backend=a.backend)
        k = a.small_calls
        tr = best(lambda: [suncal.render(sensor, one, seed=1, backend=a.backend) for _ in range(k)], 1) / k
        te = best(lambda: [suncal.estimate(sensor, f1, a.algorithm, backend=a.backend) for _ in range(k)], 1) / k
        sun1 = os.path.join(tmp, "sun1.csv")
        with open(sun1, "w") as f:
            f.write("id,s0x,s0y,s0z\n0,0.0,0.0,1.0\n")
        out1 = os.path.join(tmp, "set1")
        c1 = [a.cli, "--force", "render", "--sun", sun1, "--seed", "1", "--backend", a.backend, "--out", out1]
        tcr = best(lambda: run(c1), 10)
        c2 = [a.cli, "--force", "estimate", "--dataset", out1, "--algorithm", a.algorithm, "--backend", a.backend,
              "--out", os.path.join(tmp, "e1.csv")]  # fmt: skip
        tce = best(lambda: run(c2), 10)
    print()
    print("| stage | frames per call | python calls/s | python frames/s | CLI calls/s | CLI frames/s |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| render | 1 | {1 / tr:.0f} | {1 / tr:.0f} | {1 / tcr:.1f} | {1 / tcr:.1f} |")
    print(f"| estimate ({a.algorithm}) | 1 | {1 / te:.0f} | {1 / te:.0f} | {1 / tce:.1f} | {1 / tce:.1f} |")
    for stage, n, pc, pf, cc, cf in rows:
        name = stage if stage == "render" else f"estimate ({a.algorithm})"
        print(f"| {name} | {n} | {pc:.3g} | {pf:.0f} | {cc:.3g} | {cf:.0f} |")


if __name__ == "__main__":
    main()
