"""``python -m voxfuse ...`` (and ``torchrun -m voxfuse ...``): the ``voxfuse`` command line."""

import sys

from .cli.main import main

sys.exit(main())
