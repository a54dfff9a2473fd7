#!/usr/bin/env bash
# The suite's long variants (tests marked `slow`; `python -m pytest -q` leaves them out), e.g.
# the tight CLAS buffer under compaction. Arguments go on to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pytest -q -m slow "$@"
