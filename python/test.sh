#!/usr/bin/env bash
# Python bindings (issue 16): build the wheel with maturin, install it into a fresh virtual
# environment, and run pytest (python/tests: every call checked against the `suncal` CLI) and the
# example script. Exits non-zero on any failure; a skipped test counts as a failure.
#
# Environment: PYTHON (default python3), SUNCAL_BIN (the CLI to compare with; default
# target/debug/suncal, built with `cargo test --no-run --test cli`), SUNCAL_PY_PROFILE (cargo profile of
# the wheel: dev by default, which shares the build of `cargo test`; release for a fast wheel).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
cd "$root"
export PYTHONDONTWRITEBYTECODE=1

PY="${PYTHON:-python3}"
profile="${SUNCAL_PY_PROFILE:-dev}"
work="$(mktemp -d "${TMPDIR:-/tmp}/suncal-py.XXXXXX")"
trap 'rm -rf "$work"' EXIT
t0=$(date +%s)

if [ -z "${SUNCAL_BIN:-}" ]; then
  # The CLI as `cargo test` builds it (dev-dependencies in the feature set): after the README's
  # `cargo test` this rebuilds nothing, where `cargo build --bin suncal` would build the
  # dependencies again under the plain feature set.
  cargo test --no-run --test cli
  export SUNCAL_BIN="$root/target/debug/suncal"
fi
[ -x "$SUNCAL_BIN" ] || { echo "python/test.sh: SUNCAL_BIN=$SUNCAL_BIN is not an executable" >&2; exit 1; }

echo "python/test.sh: building the wheel (maturin, profile $profile)" >&2
"$PY" -m venv "$work/build"
"$work/build/bin/python" -m pip install -q --disable-pip-version-check "maturin>=1.16,<2"
"$work/build/bin/maturin" build --manifest-path python/Cargo.toml --profile "$profile" \
  --interpreter "$PY" --out "$work/wheels"
wheel="$(ls "$work"/wheels/suncal-*.whl)"
echo "python/test.sh: $(basename "$wheel")" >&2

echo "python/test.sh: installing into a fresh virtual environment" >&2
"$PY" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q --disable-pip-version-check "$wheel" pytest matplotlib
# The installed package, not the source tree, is what the tests import.
cd "$work"
"$work/venv/bin/python" -c "import suncal, sys; print('suncal', suncal.__version__, 'from', suncal.__file__, file=sys.stderr)"

"$work/venv/bin/python" -m pytest -p no:cacheprovider -q -rfEs "$here/tests"

echo "python/test.sh: example script" >&2
MPLBACKEND=Agg "$work/venv/bin/python" "$root/examples/python/render_estimate_calibrate.py" \
  --out "$work/example.png" --points 120
[ -s "$work/example.png" ] || { echo "python/test.sh: the example wrote no figure" >&2; exit 1; }
echo "python/test.sh: passed in $(( $(date +%s) - t0 )) s" >&2
