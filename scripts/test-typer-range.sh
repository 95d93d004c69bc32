#!/usr/bin/env bash
# Run the CLI tests under both ends of the typer range pyproject.toml allows (`make test-typer`).
# Each end is pip-installed (no deps: the venv has the rest) into build/typer-<version>/ and put
# first on PYTHONPATH, so the venv's own typer is left alone.
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${BIN:-.venv/bin}
TESTS=(tests/test_cli_errors.py tests/test_cli_root.py tests/data/test_bad_input.py)
for spec in "typer==0.12.4 click==8.1.8" "typer==0.29.4"; do
  version=${spec%% *}
  dir=build/${version/==/-}
  if [ ! -f "$dir/.installed" ]; then
    rm -rf "$dir"
    # shellcheck disable=SC2086 - the spec is several requirements
    "$BIN/pip" install -q --no-deps --target "$dir" $spec
    touch "$dir/.installed"
  fi
  echo "== $spec"
  PYTHONPATH="$PWD/$dir:$PWD${PYTHONPATH:+:$PYTHONPATH}" "$BIN/python" -c \
    "import typer, sys; print('typer', typer.__version__, 'from', typer.__file__)"
  PYTHONPATH="$PWD/$dir:$PWD${PYTHONPATH:+:$PYTHONPATH}" "$BIN/python" -m pytest -q -p no:cacheprovider "${TESTS[@]}"
done
