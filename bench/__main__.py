"""``python -m bench``: the whole performance table (see ``bench/suite.py``)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the suite and the bench_* scripts beside it

from suite import main  # noqa: E402

main()
