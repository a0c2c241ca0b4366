#!/usr/bin/env bash
# Reproduce the whole study from an empty folder: collect, train, evaluate, report.
#
#   tools/reproduce.sh --preset cpu            # the cpu-scale study (hours on 2 cores)
#   tools/reproduce.sh --preset tiny           # the same plan at tiny scale (minutes)
#   tools/reproduce.sh --preset cpu --dry-run  # print the plan
#
# Every step is one bevkit command. Finished steps are skipped, an interrupted one resumes
# (all bevkit commands checkpoint), and the time of each step is printed at the end.
# All options are passed to `bevkit study` (see `bevkit study --help`).
set -euo pipefail
cd "$(dirname "$0")/.."
BEVKIT="${BEVKIT:-bevkit}"
if ! command -v "$BEVKIT" >/dev/null 2>&1; then
    if [ -x .venv/bin/bevkit ]; then BEVKIT=.venv/bin/bevkit; else
        echo "bevkit is not installed: run 'make install' (or pip install -e .) first" >&2
        exit 1
    fi
fi
exec "$BEVKIT" study "$@"
