"""``python -m lgi_gpu.cli``: the same as ``lgi``."""

import sys

from lgi_gpu.cli.main import main

sys.exit(main())
