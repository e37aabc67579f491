#!/usr/bin/env python3
"""The whole test suite: ``python3 scripts/test.py`` (pytest in the project's venv, 2 workers).

Extra arguments are passed to pytest. Exit status: pytest's; "no tests collected" (5) is a failure.
The workers share out the tests by ``xdist_group`` (``--dist loadgroup``): the tests of one task, which
share its simulated performances (tests/conftest.py), run in one worker.
"""

import sys

from _bootstrap import run_in_venv

if __name__ == "__main__":
    args = sys.argv[1:]
    workers = [] if any(a.startswith("-n") for a in args) else ["-n", "2", "--dist", "loadgroup"]
    sys.exit(run_in_venv(["-m", "pytest", "-q", *workers, *args]))
