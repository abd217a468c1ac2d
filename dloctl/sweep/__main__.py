"""``python -m dloctl.sweep OVERRIDES``: the multirun a ``dloctl sweep`` launches (see job.py)."""

import sys

from dloctl.sweep.job import main

sys.exit(main(sys.argv[1:]))
